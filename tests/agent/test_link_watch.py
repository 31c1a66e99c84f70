"""The autopilot link watch (agent.link_watch): connection flag plus telemetry freshness."""

from agent.link_watch import LinkWatch


def run(watch: LinkWatch, ticks: int, t0: float, stamp0: int, *, advance: bool = True,
        connected: bool = True, dt: float = 0.1):
    """``ticks`` 0.1 s ticks from ``t0``; the attitude stamp advances 100 ms per tick while
    ``advance`` (else it stays at ``stamp0``). Returns (last state, t, stamp)."""
    t, stamp, st = t0, stamp0, None
    for _ in range(ticks):
        t += dt
        if advance:
            stamp += 100_000
        st = watch.update(t, connected, stamp)
    return st, t, stamp


def test_fresh_telemetry_is_up() -> None:
    st, _, _ = run(LinkWatch(1.0), 30, 0.0, 1_000_000)
    assert st is not None and not st.down and not st.stale and st.down_since_s is None


def test_frozen_stamp_is_down_since_the_last_fresh_message() -> None:
    w = LinkWatch(1.0)
    _, t_fresh, stamp = run(w, 20, 0.0, 1_000_000)
    st, _, _ = run(w, 9, t_fresh, stamp, advance=False)  # 0.9 s: not yet stale
    assert not st.down and not st.stale
    st, t, _ = run(w, 3, t_fresh + 0.9, stamp, advance=False)  # 1.2 s without a new stamp
    assert st.down and st.stale and abs(st.down_since_s - t_fresh) < 1e-9
    st, _, _ = run(w, 1, t, stamp)  # a new message: up again at once
    assert not st.down and not st.stale


def test_a_stalled_clock_is_not_a_lost_link() -> None:
    """In simulation the agent's clock is the simulator's: a stalled simulator stops both
    the clock and the stamps, which is not stale telemetry."""
    w = LinkWatch(1.0)
    _, t, stamp = run(w, 20, 0.0, 1_000_000)
    st, _, _ = run(w, 50, t, stamp, advance=False, dt=0.0)
    assert not st.down and not st.stale


def test_without_stamps_only_the_connection_flag_counts() -> None:
    w = LinkWatch(1.0)
    for k in range(50):
        st = w.update(0.1 * k, True, 0)
        assert not st.down and not st.stale
    st = w.update(5.1, False, 0)
    st = w.update(5.2, False, 0)
    assert st.down and st.stale and st.down_since_s == 5.1
    assert not w.update(5.3, True, 0).down


def test_disconnection_with_a_frozen_stamp_counts_from_the_earlier_instant() -> None:
    w = LinkWatch(1.0)
    _, t_fresh, stamp = run(w, 20, 0.0, 1_000_000)
    run(w, 30, t_fresh, stamp, advance=False)  # stale for 3 s, then MAVSDK declares it
    st = w.update(t_fresh + 3.1, False, stamp)
    assert st.down and abs(st.down_since_s - t_fresh) < 1e-9


def test_fresh_telemetry_after_a_gap_says_how_long_the_own_motion_went_unmeasured() -> None:
    w = LinkWatch(1.0)
    _, t_fresh, stamp = run(w, 20, 0.0, 1_000_000)
    st, _, _ = run(w, 5, t_fresh, stamp, advance=False)  # 0.5 s: a late message, not stale
    assert st.blind_s == 0.0
    assert run(w, 1, t_fresh + 0.5, stamp)[0].blind_s == 0.0  # no gap: nothing unmeasured
    _, t_fresh, stamp = run(w, 5, t_fresh + 0.6, stamp + 100_000)
    st, t, _ = run(w, 40, t_fresh, stamp, advance=False)  # a 4 s cut
    assert st.stale and st.blind_s == 0.0
    st, _, _ = run(w, 1, t, stamp)
    assert not st.stale and abs(st.blind_s - 4.1) < 1e-9
    assert run(w, 1, t + 0.1, stamp + 200_000)[0].blind_s == 0.0  # once only
