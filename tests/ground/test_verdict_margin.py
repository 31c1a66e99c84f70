"""The ground's convergence verdict with its margin for the estimate bias it cannot see:
the agents' estimates are biased the same way in every report (the controllers fly the
*estimated* shape), so the truth is further from the shape than the ground's figure."""

from __future__ import annotations

import numpy as np

from bench.verdict import replay
from ground.mission_core import GroundConfig
from ground.verdict import (
    DOWN_VERDICT_MARGIN,
    FORWARD_VERDICT_MARGIN,
    camera_verdict_margin,
    verdict_margin,
    window_settled,
    window_trend_ends,
)
from protocol.formation import formation_error
from protocol.messages import MissionPhase
from tests.ground.test_ground_core import grid_in_formation, team_views


def _layout_with_error(shape: np.ndarray, err: float, seed: int) -> np.ndarray:
    """Positions whose formation error against ``shape`` is ``err`` (a fixed distortion
    pattern scaled to it)."""
    d = np.random.default_rng(seed).normal(0, 1.0, shape.shape)
    lo, hi = 0.0, 5.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if formation_error(shape + mid * d, shape) < err else (lo, mid)
    return shape + lo * d


def _verdict(margin: float, truth_err: float, seen_err: float) -> tuple[bool, float]:
    """Fly 6 s of reports whose estimates show ``seen_err`` while the truth (what the
    shared bias hides) is ``truth_err``; (converged, the ground's figure)."""
    core, shape = grid_in_formation(converge_margin=margin, converge_spread_k=1.0)
    seen = _layout_with_error(shape, seen_err, 3)
    alive = frozenset(range(9))
    for k in range(60):
        core.step(k * 0.1, alive, team_views(seen, np.zeros(9), 0.02, seed=k, t=k * 0.1,
                                             local_error=0.01))
    assert truth_err >= seen_err
    return core.converged, core.team_error


def test_without_margin_the_ground_declares_a_formation_the_truth_does_not_reach() -> None:
    # the forward cameras' case measured on recorded grid9 runs: truth ~2 points above
    converged, fig = _verdict(0.0, truth_err=0.065, seen_err=0.045)
    assert converged and fig < 0.05  # a false verdict: truth 6.5 % > 5 %
    converged, _ = _verdict(FORWARD_VERDICT_MARGIN, truth_err=0.065, seen_err=0.045)
    assert not converged


def test_with_margin_a_formation_well_inside_the_threshold_still_converges() -> None:
    converged, _ = _verdict(FORWARD_VERDICT_MARGIN, truth_err=0.04, seen_err=0.02)
    assert converged


def test_margin_is_the_bias_plus_the_median_standard_error() -> None:
    assert verdict_margin([0.03, 0.03], 0.02, 1.0) == 0.02
    m = verdict_margin([0.02, 0.04, float("inf")], 0.0, 2.0)
    assert abs(m - 2 * 1.25 * 0.01 / np.sqrt(2)) < 1e-12
    assert verdict_margin([0.03], 0.01, 5.0) == 0.01
    assert camera_verdict_margin(True) == FORWARD_VERDICT_MARGIN
    assert camera_verdict_margin(False) == DOWN_VERDICT_MARGIN


def test_replayed_verdict_on_a_recorded_shape_series() -> None:
    # the bench's replay on a series shaped like recorded grid9 runs (team figure settling
    # at 4.5 %, truth 1.5-2 points above it)
    t = np.arange(0.0, 30.0, 0.5)
    team = 0.045 + 0.2 * np.exp(-t / 4.0)
    s = {"t_s": t, "team": team, "truth": team + 0.018, "threshold": 0.05, "hold_s": 3.0,
         "base_margin": FORWARD_VERDICT_MARGIN}
    plain = replay(s, margin=False)
    assert plain["declared_at_s"] is not None and plain["false_verdict"]
    assert replay(s, margin=True)["declared_at_s"] is None


def test_a_window_still_falling_through_the_threshold_is_not_settled() -> None:
    # the stalled-simulator miss: the figure fell from 14 % to 3.3 % over the window;
    # its median passed the threshold while the formation was still converging
    cfg = GroundConfig(converge_spread_k=0.0)
    t = np.arange(0.0, 3.01, 0.1)
    falling = list(zip(t, 0.12 * np.exp(-t / 0.8) + 0.025, strict=True))
    assert float(np.median([e for _, e in falling])) < 0.05  # the old rule's verdict
    assert not window_settled(falling, 0.05, cfg)
    # a flat noisy figure under the threshold settles; one over it does not
    rng = np.random.default_rng(2)
    flat = [(float(x), 0.035 + float(rng.normal(0, 0.008))) for x in t]
    assert window_settled(flat, 0.05, cfg)
    assert not window_settled([(x, e + 0.03) for x, e in flat], 0.05, cfg)
    # a rising figure whose median still passes fails at the window's end
    rising = [(x, 0.03 + 0.012 * x) for x in t]
    assert float(np.median([e for _, e in rising])) < 0.05
    assert not window_settled(rising, 0.05, cfg)
    # one wild figure does not move the robust trend
    assert window_settled([*flat[:10], (flat[10][0], 0.4), *flat[11:]], 0.05, cfg)
    lo, hi = window_trend_ends([(0.0, 0.1), (1.0, 0.08), (2.0, 0.06), (3.0, 0.04)])
    assert abs(lo - 0.1) < 1e-12 and abs(hi - 0.04) < 1e-12
    # inf (a participant not in formation) counts as worst; too few samples never settle
    assert not window_settled([(0.0, 0.01), (1.0, float("inf")), (2.0, float("inf"))],
                              0.05, cfg)
    assert not window_settled([(0.0, 0.01)], 0.05, cfg)


def _fly(core, shape: np.ndarray, errs: list[float]) -> float | None:
    """Feed the 9-vehicle core 0.1 s ticks of estimates showing the formation errors
    ``errs`` in turn; the time of its verdict (None: none)."""
    alive = frozenset(range(9))
    for k, e in enumerate(errs):
        seen = _layout_with_error(shape, e, 3)
        core.step(k * 0.1, alive, team_views(seen, np.zeros(9), 0.0, seed=k, t=k * 0.1,
                                             local_error=0.01))
        if core.converged:
            return k * 0.1
    return None


def test_the_core_gives_its_verdict_once_the_whole_window_has_settled() -> None:
    # hold window 2 s: the figure falls from 30 % to 2 % by t = 3 s, then stays
    ramp = [max(0.02, 0.30 - 0.1 * k * 0.1) for k in range(80)]
    below = next(k * 0.1 for k, e in enumerate(ramp) if e <= 0.05)  # 2.5 s
    core, shape = grid_in_formation()
    t_verdict = _fly(core, shape, ramp)
    assert t_verdict is not None and core.phase == MissionPhase.HOLD
    # about a whole hold window after the crossing (the median alone allowed half of one)
    assert t_verdict >= below + 0.75 * 2.0, t_verdict
    assert t_verdict <= below + 2.0 + 0.5, t_verdict


def test_a_long_hold_window_trend_uses_a_bounded_sample() -> None:
    # 600 s at 10 Hz: a straight line is still found exactly from the evenly spaced subset
    samples = [(0.1 * k, 0.08 - 0.00005 * k) for k in range(6000)]
    lo, hi = window_trend_ends(samples)
    assert abs(lo - 0.08) < 1e-9 and abs(hi - (0.08 - 0.00005 * 5999)) < 1e-9
