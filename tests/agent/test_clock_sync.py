"""agent.clock_sync: neighbour clock offsets from the status exchange (NTP style), clock
steps, the team clock, and the wire field that carries it (protocol.messages.AgentReport)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.clock_sync import STEP_BACK_S, ClockSync, due
from protocol.errors import DecodeError
from protocol.messages import AgentReport


def _exchange(offsets_s: list[float], edges: list[tuple[int, int]], seconds: float,
              seed: int = 0, steps: tuple[tuple[int, float, float], ...] = (),
              drift_ppm: list[float] | None = None) -> list[ClockSync]:
    """Agents with clocks ``t + offset + drift t (+ steps)`` sending status every 0.5 s
    (staggered) to their neighbours over links with random, asymmetric delays (1-30 ms)."""
    n = len(offsets_s)
    rng = np.random.default_rng(seed)
    drift = np.array(drift_ppm or [0.0] * n) * 1e-6
    nbrs = {i: [j for a, b in edges for i2, j in ((a, b), (b, a)) if i2 == i] for i in range(n)}
    syncs = [ClockSync(i) for i in range(n)]
    seq = [0] * n

    def clock(i: int, t: float) -> int:
        extra = sum(s for v, at, s in steps if v == i and t >= at)
        return int(round((t + offsets_s[i] + drift[i] * t + extra) * 1e6))

    events: list[tuple[float, int, int, int, tuple[int, int, tuple]]] = []  # arrival queue
    t = 0.0
    dt = 0.01
    next_send = [0.5 * i / n for i in range(n)]
    while t < seconds:
        for i in range(n):
            if t >= next_send[i]:
                next_send[i] += 0.5
                seq[i] += 1
                now = clock(i, t)
                echoes = syncs[i].outgoing(seq[i], now, nbrs[i])
                for j in nbrs[i]:
                    delay = rng.uniform(0.001, 0.030)
                    events.append((t + delay, j, i, seq[i], (now, syncs[i].team_ms, echoes)))
        for ev in sorted(e for e in events if e[0] <= t):
            events.remove(ev)
            t_arr, j, i, s, (send_us, team_ms, echoes) = ev
            syncs[j].incoming(i, s, send_us, echoes, team_ms, clock(j, t_arr))
        t += dt
    return syncs


def test_offsets_of_300_ms_are_estimated_within_a_few_ms() -> None:
    offsets = [0.3, -0.3, 0.12]
    syncs = _exchange(offsets, [(0, 1), (1, 2), (0, 2)], 20.0, drift_ppm=[20, -20, 5])
    for i, s in enumerate(syncs):
        for j in range(3):
            if j == i:
                continue
            est = s.offset_us(j)
            assert est is not None
            true = (offsets[j] - offsets[i]) * 1e6  # the drift adds < 1 ms by 20 s
            assert abs(est - true) < 5_000, (i, j, est, true)
            # a stamp of j's clock maps onto ours
            assert abs(s.to_own_us(j, 10_000_000) - (10_000_000 - true)) < 5_000


def test_a_clock_step_is_followed_within_a_few_exchanges() -> None:
    offsets = [0.0, 0.2]
    syncs = _exchange(offsets, [(0, 1)], 20.0, steps=((1, 10.0, 0.5),))
    assert syncs[0].steps_detected >= 1
    assert syncs[0].steps_by_peer() == {1: syncs[0].steps_detected}  # the agent's resync
    assert abs(syncs[0].offset_us(1) - 700_000) < 5_000
    assert abs(syncs[1].offset_us(0) + 700_000) < 5_000


def test_team_clock_is_agreed_along_a_line() -> None:
    offsets = [0.25, -0.3, 0.1, -0.05]
    syncs = _exchange(offsets, [(0, 1), (1, 2), (2, 3)], 40.0, seed=3)
    team = [offsets[i] + syncs[i].team_offset_us * 1e-6 for i in range(4)]
    assert max(team) - min(team) < 0.01, team  # the four agree on team time within 10 ms


def test_unknown_neighbour_stamps_pass_unchanged_and_foreign_echoes_are_ignored() -> None:
    s = ClockSync(0)
    assert s.offset_us(5) is None and s.to_own_us(5, 1234) == 1234
    s.incoming(5, 1, 1_000_000, [(3, 1, 10)], 0, 2_000_000)  # an echo meant for agent 3
    assert s.offset_us(5) is None
    s.incoming(5, 2, 1_000_000, [(0, 77, 10)], 0, 2_000_000)  # echo of a status never sent
    assert s.bad_echoes == 1 and s.offset_us(5) is None


def _report(**kw: object) -> AgentReport:
    base = dict(sender=2, sequence=7, stamp_us=5, phase="formation", failsafes=(),
                altitude_m=20.0, gains_version=1, local_error=0.1, avoidance_rad=0.0,
                stopped=False, gridlock="", speed_mps=1.0, neighbours=())
    base.update(kw)
    return AgentReport(**base)  # type: ignore[arg-type]


def test_report_clock_field_round_trips_and_old_reports_still_decode() -> None:
    clock = (123_456_789, -42, ((0, 65535, 17), (4, 3, 0)))
    rep = _report(clock=clock)
    assert AgentReport.decode(rep.encode()).clock == clock
    old = _report()
    assert AgentReport.decode(old.encode()).clock is None
    # the clock adds a few bytes per neighbour only
    assert len(rep.encode()) - len(old.encode()) <= 9 + 3 + 2 + 2 * 8
    for bad in [(1, 2, ((0, 70000, 1),)), (1, 2, ((0, 1, -1),)), (1, 2**40, ())]:
        with pytest.raises(DecodeError):
            AgentReport.decode(_report(clock=bad).encode())


def test_a_burst_of_slow_scattered_exchanges_is_not_taken_for_a_step() -> None:
    """A stalled process delivers a few exchanges late and off by tens of ms: the estimate
    stays put (the newest samples disagree with each other and came slowly)."""
    s = ClockSync(0)
    seq = 0
    off = 250_000  # neighbour's clock minus ours (µs)

    def exchange(t: int, d_out: int, d_back: int, extra: int = 0) -> None:
        nonlocal seq
        seq += 1
        s.outgoing(seq, t, [1])
        t2 = t + d_out + off  # neighbour clock at arrival
        t3 = t2 + 1000 + extra
        s.incoming(1, seq, t3, [(0, seq & 0xFFFF, 1000 // 100)], 0, t3 - off + d_back)

    for k in range(16):
        exchange(1_000_000 * k, 2000, 2000)
    assert abs(s.offset_us(1) - off) < 500
    for k, (a, b) in enumerate([(2000, 90_000), (2000, 70_000), (60_000, 2000), (2000, 80_000)]):
        exchange(20_000_000 + 500_000 * k, a, b)
    assert abs(s.offset_us(1) - off) < 1500 and s.steps_detected == 0


def test_due_counts_a_clock_that_stepped_back_as_due() -> None:
    """Periodic messages on this vehicle's clock (status, feed-forward, the per-neighbour
    estimate interval): a backwards step must not hold them for the step's length."""
    assert due(10.5, 10.0, 0.5) and not due(10.4, 10.0, 0.5)
    assert due(8.0, 10.0, 0.5)  # stepped back 2 s: due at once, not at 10.5
    assert due(40.0, 10.0, 0.5)  # a forward step: due as well
    # a clock extrapolated between the simulator's clock messages falls back a little when
    # one arrives: that is no step (a status sent at once would go out of order)
    assert not due(9.8, 10.0, 0.5) and not due(10.0 - STEP_BACK_S + 0.01, 10.0, 0.5)

