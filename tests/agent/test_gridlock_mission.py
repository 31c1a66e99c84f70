"""The gridlock mission's start (``deploy/missions/grid9_gridlock.yaml``) is a real
gridlock of the agents' own flight code: a team of pure agent cores (law, the avoidance
they fly; ``bench.gridlock_search.fly``) stays blocked far from the formation with slot
swaps off and converges with them on, without a collision (separation > 0.5 m), with
exact fixes and under the process swarm's sensing (``Sensing``: noisy fixes at 1 Hz
arriving late, second-hand positions from the neighbours' status)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.gridlock_search import Sensing, fly
from ground.gains import design_gains
from protocol.gains_file import dumps_gains
from protocol.mission import load_mission


@pytest.fixture(scope="module")
def case() -> tuple:
    on, off = load_mission("grid9_gridlock"), load_mission("grid9_gridlock_off")
    assert on.sim.spawn == off.sim.spawn and on.formation == off.formation
    assert on.flight.gridlock and not off.flight.gridlock
    shape = np.asarray(on.formation.shape, float)
    gains = dumps_gains(design_gains(shape, on.formation.adjacency())).encode()
    return on, shape, gains, np.asarray(on.sim.spawn, float)


@pytest.mark.timeout(900)
def test_stays_gridlocked_without_swaps(case: tuple) -> None:
    m, shape, gains, start = case
    r = fly(shape, gains, start, m.flight, gridlock=False, t_end=130.0)
    # blocked far from the formation (agents creep around each other, never converge)
    assert r["t_conv_s"] is None and r["final_error"] > 0.3
    assert r["min_sep_m"] > 0.5


@pytest.mark.timeout(900)
def test_converges_with_swaps(case: tuple) -> None:
    m, shape, gains, start = case
    r = fly(shape, gains, start, m.flight, gridlock=True, t_end=130.0)
    assert r["t_conv_s"] is not None and r["final_error"] < 0.05
    assert r["swaps"] > 0 and r["min_sep_m"] > 0.5


@pytest.mark.timeout(900)
def test_process_swarm_sensing_stays_gridlocked_without_swaps(case: tuple) -> None:
    m, shape, gains, start = case
    r = fly(shape, gains, start, m.flight, gridlock=False, t_end=170.0,
            sensing=Sensing(seed=1))
    assert r["t_conv_s"] is None and r["final_error"] > 0.3
    assert r["min_sep_m"] > 0.5


@pytest.mark.timeout(900)
def test_process_swarm_sensing_converges_with_swaps(case: tuple) -> None:
    m, shape, gains, start = case
    r = fly(shape, gains, start, m.flight, gridlock=True, t_end=80.0, sensing=Sensing(seed=1))
    assert r["t_conv_s"] is not None and r["final_error"] < 0.05
    assert r["swaps"] > 0 and r["min_sep_m"] > 0.5
