"""The ground's convergence verdict on a hold window of formation-error figures: the margin
for what the ground cannot see (:func:`verdict_margin`, :func:`camera_verdict_margin`) and
the settled-window rule (:func:`window_settled`: the median and the robust trend line at
both ends within the threshold). Pure; ``ground.mission_core`` applies it."""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np


class MarginConfig(Protocol):
    """The verdict margin's settings (``ground.mission_core.GroundConfig`` has them)."""

    converge_margin: float  # the bias the ground cannot see (formation-error units)
    converge_spread_k: float  # the factor on the standard error of the window's median


#: verdict margins (formation-error units) of :func:`camera_verdict_margin`: the part of
#: the true formation error the agents' estimates cannot show the ground (their shared
#: biases: the controllers drive the *estimated* shape to the desired one), measured as the
#: truth minus the ground's figure at its verdicts on recorded runs (``bench/verdict.py``):
#: forward cameras (grid9) up to +3.5 points; downward cameras' estimates are ~1 % off and
#: the recent triangle3 verdicts all had the truth below the threshold (0: the spread term)
FORWARD_VERDICT_MARGIN = 0.02
DOWN_VERDICT_MARGIN = 0.0
#: the standard error of the window's median counts this many times in the margin
VERDICT_SPREAD_K = 1.0


def verdict_margin(figures: list[float], base: float, spread_k: float) -> float:
    """Margin added to the median of a hold window's formation-error ``figures`` before it
    is compared with the threshold: ``base`` (the bias the ground cannot see) plus
    ``spread_k`` times the standard error of the median (``1.25 std / sqrt(n)`` over the
    finite figures; none with fewer than 2)."""
    f = np.asarray([x for x in figures if math.isfinite(x)], float)
    se = 1.25 * float(np.std(f)) / math.sqrt(len(f)) if len(f) >= 2 else 0.0
    return float(base) + float(spread_k) * se


def camera_verdict_margin(oblique: bool) -> float:
    """The ground's default bias margin: :data:`FORWARD_VERDICT_MARGIN` when any camera of
    the mission looks less than 45 deg below the horizon (``oblique``), else
    :data:`DOWN_VERDICT_MARGIN`."""
    return FORWARD_VERDICT_MARGIN if oblique else DOWN_VERDICT_MARGIN


#: the trend line of a hold window uses at most this many of its samples (pairs ~ n^2 / 2)
TREND_MAX_SAMPLES = 120


def window_trend_ends(samples: list[tuple[float, float]]) -> tuple[float, float]:
    """Theil-Sen line (the median of the pairwise slopes, robust to a few outliers) through
    the finite ``(t_s, figure)`` ``samples``: its values at the window's first and last
    sample times (formation-error units); NaN for both with fewer than 2 finite samples."""
    pts = np.asarray([(t, e) for t, e in samples if math.isfinite(e)], float)
    if len(pts) < 2:
        return math.nan, math.nan
    if len(pts) > TREND_MAX_SAMPLES:  # a long hold window: evenly spaced samples of it
        pts = pts[np.linspace(0, len(pts) - 1, TREND_MAX_SAMPLES).round().astype(int)]
    t, e = pts[:, 0] - pts[0, 0], pts[:, 1]
    a, b = np.triu_indices(len(t), 1)
    dt = t[b] - t[a]
    ok = dt > 0
    slope = float(np.median((e[b] - e[a])[ok] / dt[ok])) if ok.any() else 0.0
    at0 = float(np.median(e - slope * t))
    return at0, at0 + slope * float(t[-1])


def window_settled(samples: list[tuple[float, float]], threshold: float,
                   cfg: MarginConfig) -> bool:
    """Whether a hold window's time-ordered ``(t_s, figure)`` ``samples`` (formation-error
    units; inf counts as worst) show a formation settled within ``threshold``: the median
    plus the verdict margin (:func:`verdict_margin`) is at or below it, and so is the
    window's robust trend line (:func:`window_trend_ends`) at both ends, plus the same
    margin: within the threshold for the whole window, not on average.

    The trend test is what makes the window a hold. A figure still falling through the
    threshold passes the median halfway down, while the formation is still converging and
    the truth lags the agents' estimates (issue 18's campaign: a team held at a true
    5.2-5.6 % after a stalled simulator, on a verdict whose window started at 12 %). A
    flat noisy figure passes both tests alike; a rising one fails at the window's end."""
    if len(samples) < 2:
        return False
    figs = [e if math.isfinite(e) else math.inf for _, e in samples]
    margin = verdict_margin(figs, cfg.converge_margin, cfg.converge_spread_k)
    if not float(np.median(figs)) + margin <= threshold:
        return False
    lo, hi = window_trend_ends(samples)
    return bool(max(lo, hi) + margin <= threshold)
