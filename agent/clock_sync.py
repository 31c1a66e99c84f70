"""Neighbour clock offsets, estimated from the status exchange (pure core; no host clock).

Every vehicle's computer has its own clock. Frame pairing (capture stamps of two vehicles
within ``agent.vision_engine.MAX_STAMP_GAP_US``) and the gridlock rounds need them related,
and Zenoh's own timestamps cannot be used (on one host they would hide the offsets the
simulator gives each vehicle). So each status message carries, NTP style
(``protocol.messages.AgentReport.clock``):

- its send stamp ``t3`` on the sender's clock (µs),
- per neighbour ``j`` whose status it has received: the low 16 bits of j's last status
  sequence number and the hold time ``t3 - t2`` (0.1 ms units) since it arrived at ``t2``,
- the sender's team-clock correction (ms, below).

When agent i receives from j an echo of its own status ``s`` (sent at ``t1`` on i's clock,
remembered here by sequence number), arriving at ``t4``: ``offset = ((t2 - t1) + (t3 - t4))
/ 2`` with ``t2 = t3 - hold`` estimates ``clock_j - clock_i`` free of the (symmetric part
of the) transport delay ``delay = (t4 - t1) - hold``. :meth:`ClockSync.offset_us` takes the
median of the lowest-delay half of the newest :attr:`ClockSync.WINDOW` samples; four
consistent quick samples far from the estimate (a clock step) restart the window.

Team clock (gridlock rounds): each agent keeps a correction ``c`` such that ``own clock +
c`` is a time the team agrees on: at every neighbour report, ``c`` moves halfway towards
the mean of the neighbours' ``offset_j + c_j`` and its own ``c`` (consensus; any common value
will do, the team converges to one).
"""

from __future__ import annotations

import statistics
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

#: an echo's hold time is sent in these units (µs) and must fit 16 bits
HOLD_UNIT_US = 100
MAX_HOLD_US = HOLD_UNIT_US * 0xFFFF
#: a sample this far (µs) from the estimate, three times in a row and consistent: a step
STEP_US = 20_000


#: a clock reading this far below the last one is a backwards step, not jitter (s): in
#: simulation the vehicle's clock is extrapolated between the simulator's clock messages
#: and falls back by up to a few tenths of a second when one arrives on a loaded machine
STEP_BACK_S = 1.0


def due(now_s: float, last_s: float, period_s: float) -> bool:
    """True when ``period_s`` seconds have passed since ``last_s`` on a clock that may step
    (this vehicle's clock, ``agent.shell.AgentShell.now``). A clock that went back by more
    than :data:`STEP_BACK_S` (a backwards step) counts as due: without that a step of -2 s
    silenced the agent's status for 2.5 s and the ground counted the vehicle lost. A
    smaller fall (jitter) does not: messages would go out of order and twice as often."""
    return now_s - last_s >= period_s or now_s < last_s - STEP_BACK_S


@dataclass(frozen=True)
class OffsetSample:
    """One exchange: at ``t_us`` (own clock) neighbour's clock minus ours ``offset_us``,
    with round-trip transport delay ``delay_us`` (µs)."""

    t_us: int
    offset_us: float
    delay_us: int


@dataclass
class _Peer:
    last_seq16: int | None = None
    last_recv_us: int = 0
    team_ms: int = 0
    samples: deque[OffsetSample] = field(default_factory=lambda: deque(maxlen=ClockSync.WINDOW))
    estimate_us: float | None = None
    steps: int = 0  # clock steps detected on this link (either side's clock)


class ClockSync:
    """Clock offsets of the neighbours of agent ``own_id`` (module docstring). All times are
    integer microseconds on this agent's clock unless named otherwise."""

    WINDOW = 16
    #: consecutive consistent samples that make a clock step (restart the window)
    STEP_SAMPLES = 4
    #: own sends remembered for matching echoes
    SENT = 64

    def __init__(self, own_id: int) -> None:
        self.own_id = int(own_id)
        self._sent: deque[tuple[int, int]] = deque(maxlen=self.SENT)
        self._peers: dict[int, _Peer] = {}
        #: team-clock correction (µs): own clock + this = team time
        self.team_offset_us = 0.0
        self.bad_echoes = 0

    # ------------------------------------------------------------------ outgoing
    def outgoing(self, sequence: int, t_send_us: int, peers: Iterable[int]
                 ) -> tuple[tuple[int, int, int], ...]:
        """Record the send of own status ``sequence`` at ``t_send_us`` and return the echo
        entries ``(peer, peer_seq16, hold_units)`` for ``peers`` heard from recently."""
        self._sent.append((int(sequence) & 0xFFFF, int(t_send_us)))
        out = []
        for j in sorted(set(peers)):
            p = self._peers.get(j)
            if p is None or p.last_seq16 is None:
                continue
            hold = int(t_send_us) - p.last_recv_us
            if 0 <= hold <= MAX_HOLD_US:
                out.append((j, p.last_seq16, hold // HOLD_UNIT_US))
        return tuple(out)

    def cancel_last(self) -> None:
        """Forget the last :meth:`outgoing` record (that status was not sent after all)."""
        if self._sent:
            self._sent.pop()

    @property
    def team_ms(self) -> int:
        """The team-clock correction to publish (ms)."""
        return int(round(self.team_offset_us / 1000.0))

    # ------------------------------------------------------------------ incoming
    def incoming(self, j: int, sequence: int, t_send_us: int,
                 echoes: Iterable[tuple[int, int, int]], team_ms: int, t_recv_us: int) -> None:
        """Neighbour ``j``'s status ``sequence``, sent at ``t_send_us`` (j's clock) with
        ``echoes`` and team correction ``team_ms``, arrived at ``t_recv_us`` (own clock)."""
        if j == self.own_id:
            return
        p = self._peers.setdefault(j, _Peer())
        p.last_seq16 = int(sequence) & 0xFFFF
        p.last_recv_us = int(t_recv_us)
        p.team_ms = int(team_ms)
        for k, seq16, hold_units in echoes:
            if k != self.own_id:
                continue
            t1 = next((t for s, t in reversed(self._sent) if s == seq16), None)
            if t1 is None:
                self.bad_echoes += 1
                continue
            hold = int(hold_units) * HOLD_UNIT_US
            delay = (int(t_recv_us) - t1) - hold
            if delay < 0 or delay > 5_000_000:  # an impossible exchange (or a clock step)
                self.bad_echoes += 1
                continue
            theta = int(t_send_us) - (hold + t1 + int(t_recv_us)) / 2.0
            self._add(p, OffsetSample(int(t_recv_us), theta, delay))
        if p.estimate_us is not None:
            self._update_team()

    def _add(self, p: _Peer, s: OffsetSample) -> None:
        p.samples.append(s)
        n = self.STEP_SAMPLES
        if p.estimate_us is not None and len(p.samples) >= max(n, self.WINDOW // 2):
            # a step: the newest samples agree with each other, far from the estimate, and
            # came over quick exchanges (a stalled process gives slow, scattered ones)
            quick = sorted(x.delay_us for x in p.samples)[len(p.samples) // 2] * 2 + 5_000
            last = list(p.samples)[-n:]
            offs = [x.offset_us - p.estimate_us for x in last]
            if all(abs(o) > STEP_US for o in offs) and max(offs) - min(offs) < STEP_US \
                    and (min(offs) > 0 or max(offs) < 0) and \
                    all(x.delay_us <= quick for x in last):
                p.steps += 1
                p.samples = deque(last, maxlen=self.WINDOW)
        best = sorted(p.samples, key=lambda x: x.delay_us)[:max(1, (len(p.samples) + 1) // 2)]
        p.estimate_us = float(statistics.median(x.offset_us for x in best))

    def _update_team(self) -> None:
        views = [self.team_offset_us] + [p.estimate_us + p.team_ms * 1000.0
                                         for p in self._peers.values()
                                         if p.estimate_us is not None]
        self.team_offset_us += 0.5 * (sum(views) / len(views) - self.team_offset_us)

    # ------------------------------------------------------------------ queries
    def offset_us(self, j: int) -> float | None:
        """Estimated ``clock_j - own clock`` (µs), None before one exchange completed."""
        p = self._peers.get(j)
        return None if p is None else p.estimate_us

    def to_own_us(self, j: int, stamp_us: int) -> int:
        """A stamp on neighbour ``j``'s clock on the own clock (unchanged while unknown)."""
        off = self.offset_us(j)
        return int(stamp_us) if off is None else int(round(stamp_us - off))

    @property
    def steps_detected(self) -> int:
        """Clock steps detected on all links so far (peers are never forgotten)."""
        return sum(p.steps for p in self._peers.values())

    def steps_by_peer(self) -> dict[int, int]:
        """``{neighbour: clock steps detected on its link so far}``: a change means the
        offset estimate restarted, and stamps mapped before it were off by the step."""
        return {j: p.steps for j, p in self._peers.items()}

    def snapshot(self) -> dict[int, float]:
        """``{neighbour: offset ms}`` of every neighbour with an estimate (0.1 ms)."""
        return {j: round(p.estimate_us / 1000.0, 1) for j, p in sorted(self._peers.items())
                if p.estimate_us is not None}
