"""Which ground commands an agent may act on: identity, sequence, freshness (pure).

A command reaches the agent's core only if (in this order):

1. its sender is the ground station (``protocol.messages.GROUND_SENDER``; in secure mode
   the access control of every agent already admits ``ground/cmd`` only from the
   certificate ``ground``), else refused ``identity``;
2. its sequence number is not older than the last command acted on from that sender,
   else refused ``replay`` (the same number again passes as a *repeat*: the core only
   repeats its acknowledgement); the ground numbers commands from its wall clock, so the
   numbers keep increasing across a ground restart (``ground.station``);
3. it is younger than ``window_s``, else refused ``stale`` (or ``future``), or there is
   no ground clock yet, refused ``no_ground_clock`` (the ground resends every second).

Age without trusting clocks to agree: the ground stamps its status (2 Hz) and commands
with its own wall clock. The gate keeps the smallest ``receive time - stamp`` of the recent
ground status messages (this agent's clock minus the ground's, plus the shortest transit)
and measures a command's age as its own ``receive time - stamp`` minus that offset. A
constant offset between the two clocks (issue 19) cancels; what remains is the command's
extra delay, which is what a replayed or held-back command has. A ground restart (a new
status epoch) starts the offset afresh.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
from enum import StrEnum

from protocol.messages import GROUND_SENDER


class Verdict(StrEnum):
    """What the gate says about one command."""

    ACCEPT = "accept"  # new: the core acts on it
    REPEAT = "repeat"  # the last command again: the core repeats its ack
    IDENTITY = "identity"
    REPLAY = "replay"
    STALE = "stale"
    FUTURE = "future"
    NO_CLOCK = "no_ground_clock"

    @property
    def passes(self) -> bool:
        """Whether the command goes on to the core."""
        return self in (Verdict.ACCEPT, Verdict.REPEAT)


@dataclass(frozen=True)
class GateConfig:
    """``window_s``: oldest command acted on (seconds of extra delay);
    ``clock_samples``: ground status messages the offset is taken over."""

    window_s: float = 5.0
    clock_samples: int = 20


class CommandGate:
    """The agent's command gate (module docstring). Times are integer microseconds of
    wall clocks: ``stamp_us`` the sender's, ``recv_us`` this agent's."""

    def __init__(self, config: GateConfig | None = None) -> None:
        self.cfg = config or GateConfig()
        if self.cfg.window_s <= 0 or self.cfg.clock_samples < 1:
            raise ValueError("window_s must be > 0 and clock_samples >= 1")
        self._offsets: deque[int] = deque(maxlen=self.cfg.clock_samples)
        self._epoch: int | None = None
        self._last_seq: dict[int, int] = {}
        self.refused: Counter[str] = Counter()

    def observe_ground_clock(self, epoch: int, stamp_us: int, recv_us: int) -> None:
        """A ground status stamped ``stamp_us`` (ground clock) of run ``epoch`` arrived at
        ``recv_us`` (our clock)."""
        if epoch != self._epoch:
            self._epoch = epoch
            self._offsets.clear()
        self._offsets.append(int(recv_us) - int(stamp_us))

    @property
    def clock_offset_us(self) -> int | None:
        """Our clock minus the ground's plus the shortest transit (µs), None before any
        ground status."""
        return min(self._offsets) if self._offsets else None

    def age_s(self, stamp_us: int, recv_us: int) -> float | None:
        """Extra delay of a message stamped ``stamp_us`` received at ``recv_us`` (s)."""
        off = self.clock_offset_us
        if off is None:
            return None
        return (int(recv_us) - int(stamp_us) - off) * 1e-6

    def check(self, sender: int, seq: int, stamp_us: int, recv_us: int) -> Verdict:
        """The verdict on one command; a passing new command becomes the last one acted
        on, a refused one is counted in :attr:`refused` by reason."""
        v = self._verdict(sender, seq, stamp_us, recv_us)
        if v == Verdict.ACCEPT:
            self._last_seq[sender] = seq
        elif not v.passes:
            self.refused[v.value] += 1
        return v

    def _verdict(self, sender: int, seq: int, stamp_us: int, recv_us: int) -> Verdict:
        if sender != GROUND_SENDER:
            return Verdict.IDENTITY
        last = self._last_seq.get(sender)
        if last is not None and seq < last:
            return Verdict.REPLAY
        age = self.age_s(stamp_us, recv_us)
        if age is None:
            return Verdict.NO_CLOCK
        if age > self.cfg.window_s:
            return Verdict.STALE
        if age < -self.cfg.window_s:
            return Verdict.FUTURE
        return Verdict.REPEAT if seq == last else Verdict.ACCEPT
