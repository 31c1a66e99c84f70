"""Link budget: a wire-cost model and a per-stream token bucket that never overspends.

Wire-cost model (Zenoh 1.10 over TCP or mutual TLS, shared memory off; see docs STACK.md,
checked by ``bench/wire.py`` against a loopback capture, ``--secure`` for TLS):

    body(payload) = payload + ZENOH_FRAME_BYTES (+ key suffix when the subscriber used a
                    wildcard)
    tls(body)     = body + TLS_RECORD_BYTES per TLS record of <= TLS_RECORD_PLAINTEXT bytes
                    (TLS 1.3: 5 B header + 1 B inner content type + 16 B AEAD tag)
    wire(payload) = tls(body) (body without TLS) + TCPIP_HEADER_BYTES per TCP segment

``tls=True`` is the default: swarms run secure by default (``protocol.security``); a run
with ``--insecure`` passes ``tls=False`` where it counts exactly (the profiler, the wire
bench) and otherwise over-counts by one record header per message (conservative).

plus, on the reverse direction, one TCP ACK per segment (``TCPIP_HEADER_BYTES``) and
Zenoh keep-alives (``KEEPALIVE_BYTES_PER_S`` each way, per session pair, more over TLS:
``keepalive_bytes_per_s``) when idle. The TLS handshake (a few KB once per link,
``TLS_HANDSHAKE_BYTES``) is a start-up cost, not a rate.

:class:`TokenBucket` is a token bucket whose tokens come back exactly ``window_s`` after
they were spent ("sliding-window" bucket): the bytes sent in *any* window of length
``window_s`` never exceed ``capacity``. (A classic rate + burst bucket only bounds a 1 s
window by burst + rate, which is either loose or forbids large messages.)

:class:`FeatureRatePlanner` is the sender's policy: given the stream budget, the bytes per
feature and per frame, it picks features per frame and frame rate, and per frame trims the
feature count to the tokens actually available (skipping the frame if fewer than
``min_features`` fit).

:class:`LinkBudget` is the one budget of everything an agent sends to its neighbours: the
feature stream, its status and its coordination messages travel every directed vehicle link
(a put on ``uav/<i>/<stream>`` reaches each subscribed neighbour over its own session), so
one sliding-window bucket of ``budget - overhead`` bytes per window bounds them together.
``overhead`` is what the sender emits on the link without putting anything (Zenoh
keep-alives and the TCP ACKs of the neighbour's messages); the control streams (status,
coordination) may spend every token, the feature stream only what leaves the control
reserve free, so the small safety-relevant messages are never starved by frames. Acks go to
the ground only and are not on a vehicle link.
"""

from __future__ import annotations

import math
import threading
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

ZENOH_FRAME_BYTES = 11
TCPIP_HEADER_BYTES = 52  # IPv4 20 + TCP 20 + timestamp option 12
DEFAULT_MSS = 1448  # Ethernet MTU 1500; loopback has MTU 65536 (one segment per message)
LOOPBACK_MSS = 65483
KEEPALIVE_BYTES_PER_S = 45.0
TLS_RECORD_BYTES = 22  # TLS 1.3 record: 5 B header + 1 B content type + 16 B AEAD tag
TLS_RECORD_PLAINTEXT = 16384  # largest TLS record payload
TLS_HANDSHAKE_BYTES = 3500  # mutual TLS 1.3 + zenoh open, EC P-256 (both ways; ~3.4 KB measured)


def tls_bytes(body_len: int) -> int:
    """Bytes of ``body_len`` plaintext bytes once in TLS 1.3 records."""
    return body_len + max(1, math.ceil(body_len / TLS_RECORD_PLAINTEXT)) * TLS_RECORD_BYTES


def wire_bytes(payload_len: int, *, key_suffix_len: int = 0, mss: int = DEFAULT_MSS,
               tls: bool = True) -> int:
    """Estimated bytes on the wire (forward direction) for one Zenoh put of
    ``payload_len`` bytes: payload + Zenoh framing (+ TLS records when ``tls``) + TCP/IP
    headers per segment."""
    if payload_len < 0:
        raise ValueError("payload_len must be >= 0")
    body = payload_len + ZENOH_FRAME_BYTES + key_suffix_len
    if tls:
        body = tls_bytes(body)
    segments = max(1, math.ceil(body / mss))
    return body + segments * TCPIP_HEADER_BYTES


def ack_bytes(payload_len: int, *, key_suffix_len: int = 0, mss: int = DEFAULT_MSS,
              tls: bool = True) -> int:
    """Estimated reverse-direction bytes (TCP ACKs) caused by one put (upper bound: one
    ACK per segment; delayed ACKs often halve it)."""
    body = payload_len + ZENOH_FRAME_BYTES + key_suffix_len
    if tls:
        body = tls_bytes(body)
    return max(1, math.ceil(body / mss)) * TCPIP_HEADER_BYTES


def keepalive_bytes_per_s(tls: bool = True, lease_ms: float = 10_000.0) -> float:
    """Idle keep-alive bytes per second, each way, per session pair (a keep-alive is one
    small Zenoh message; over TLS it travels in its own record). Zenoh sends
    ``keep_alive = 4`` per link lease: 0.4 /s at its default 10 s lease, where
    :data:`KEEPALIVE_BYTES_PER_S` was measured."""
    per_s = 4.0 / (float(lease_ms) / 1000.0)
    each = KEEPALIVE_BYTES_PER_S / 0.4 + (TLS_RECORD_BYTES if tls else 0)
    return per_s * each


class TokenBucket:
    """At most ``capacity`` bytes in any window of ``window_s`` seconds.

    ``guard_s`` makes tokens come back that much later: the send times are then at most
    ``capacity`` per ``window_s + guard_s``, so transmit jitter up to ``guard_s`` (messages
    leaving the host later than they were handed to Zenoh, bunching on the wire) still keeps
    every ``window_s`` window on the wire within ``capacity``.

    Time is passed in explicitly (seconds, any monotonic origin) so the policy is pure and
    testable. ``try_spend`` either records the spend and returns True, or leaves the state
    unchanged and returns False.
    """

    def __init__(self, capacity: float, window_s: float = 1.0, guard_s: float = 0.0) -> None:
        if capacity <= 0 or window_s <= 0 or guard_s < 0:
            raise ValueError("capacity and window_s must be > 0, guard_s >= 0")
        self.capacity = float(capacity)
        self.window_s = float(window_s) + float(guard_s)
        self._spent: deque[tuple[float, int]] = deque()
        self._in_window = 0
        self._last = -math.inf

    def _expire(self, now_s: float) -> None:
        if now_s < self._last:
            raise ValueError("time went backwards")
        self._last = now_s
        horizon = now_s - self.window_s
        while self._spent and self._spent[0][0] <= horizon:
            self._in_window -= self._spent.popleft()[1]

    def available(self, now_s: float) -> float:
        """Bytes that may be spent at ``now_s``."""
        self._expire(now_s)
        return self.capacity - self._in_window

    def try_spend(self, now_s: float, nbytes: int) -> bool:
        """Spend ``nbytes`` at ``now_s`` if they fit; True if spent."""
        if nbytes < 0:
            raise ValueError("nbytes must be >= 0")
        if nbytes > self.available(now_s):
            return False
        self._spent.append((now_s, int(nbytes)))
        self._in_window += int(nbytes)
        return True

    def next_time_for(self, now_s: float, nbytes: int) -> float:
        """Earliest time >= now_s at which ``nbytes`` would fit (inf if never)."""
        if nbytes > self.capacity:
            return math.inf
        free = self.available(now_s)
        if nbytes <= free:
            return now_s
        for t, b in self._spent:
            free += b
            if nbytes <= free:
                return t + self.window_s
        return math.inf


@dataclass(frozen=True)
class FramePlan:
    """Steady-state plan: ``features`` per frame at ``rate_hz``; ``wire_bytes_per_s`` the
    resulting estimated stream rate."""

    features: int
    rate_hz: float
    frame_wire_bytes: int
    wire_bytes_per_s: float


class FeatureRatePlanner:
    """Chooses features per frame and frame rate inside a stream budget.

    header_bytes: encoded size of a frame with zero features (bytes);
    feature_bytes: bytes each feature adds (keypoint 4 B + descriptor dim B; fractional for
    bit-packed forms, e.g. 45 bits = 5.625 B: ``agent.vision.features.link_feature_bytes``);
    budget_bytes_per_s: the stream's share of the link, in estimated wire bytes per second;
    guard_s: transmit-jitter guard of the bucket (see :class:`TokenBucket`); the plan keeps
    the mean rate within ``budget * window / (window + guard)`` so the guard never throttles.
    frame_bytes: optional ``n -> payload bytes`` upper bound of a frame with ``n`` features
    (variable-length keypoint codes: ``agent.vision.features.link_frame_bytes``); when given
    it replaces ``header_bytes + n * feature_bytes``.
    tls: count TLS record overhead (:func:`wire_bytes`; default True, the secure default).
    link: the sender's :class:`LinkBudget`; when given, frames spend from it (stream
    ``"features"``) instead of a bucket of their own, ``budget_bytes_per_s`` defaults to
    its feature share, and ``mss``/``tls``/``window_s``/``guard_s`` are the link's.
    """

    def __init__(self, *, budget_bytes_per_s: float | None = None, header_bytes: int,
                 feature_bytes: float, target_rate_hz: float = 2.0, max_features: int = 60,
                 min_features: int = 20, mss: int = DEFAULT_MSS, window_s: float = 1.0,
                 guard_s: float = 0.1, frame_bytes: Callable[[int], int] | None = None,
                 tls: bool = True, link: LinkBudget | None = None) -> None:
        if min_features < 1 or max_features < min_features:
            raise ValueError("need 1 <= min_features <= max_features")
        if target_rate_hz <= 0:
            raise ValueError("target_rate_hz must be > 0")
        self.link = link
        if link is not None:
            mss, tls, window_s, guard_s = link.mss, link.tls, link.window_s, link.guard_s
            if budget_bytes_per_s is None:
                budget_bytes_per_s = link.feature_bytes_per_s
        if budget_bytes_per_s is None:
            raise ValueError("budget_bytes_per_s is required without a link budget")
        self.budget = float(budget_bytes_per_s)
        self.header_bytes = int(header_bytes)
        if feature_bytes <= 0:
            raise ValueError("feature_bytes must be > 0")
        self.feature_bytes = float(feature_bytes)
        self.frame_bytes = frame_bytes
        self.target_rate_hz = float(target_rate_hz)
        self.max_features = int(max_features)
        self.min_features = int(min_features)
        self.mss = int(mss)
        self.tls = bool(tls)
        self.window_s = float(window_s)
        self.guard_s = float(guard_s)
        self.bucket = TokenBucket(self.budget * window_s, window_s, guard_s)
        #: what the send times may average so that the guarded bucket never throttles
        self.effective_budget = self.budget * window_s / (window_s + guard_s)
        self._plan = self.plan()

    def frame_wire(self, n: int) -> int:
        """Estimated wire bytes of one frame with ``n`` features (a few bytes of msgpack
        length prefixes are covered by the 3-byte allowance; bit-packed blobs pad to whole
        bytes: one more byte when ``feature_bytes`` is fractional)."""
        if self.frame_bytes is not None:
            return wire_bytes(int(self.frame_bytes(n)), mss=self.mss, tls=self.tls)
        fb = self.feature_bytes
        body = math.ceil(n * fb - 1e-9) + (0 if fb.is_integer() else 1)
        return wire_bytes(self.header_bytes + body + 3, mss=self.mss, tls=self.tls)

    def plan(self) -> FramePlan:
        """Most features (<= max) at the target rate; if even ``min_features`` do not fit at
        the target rate, ``min_features`` at the highest rate that fits."""
        per_frame = self.effective_budget / self.target_rate_hz
        n = self.max_features
        while n > self.min_features and self.frame_wire(n) > per_frame:
            n -= 1
        rate = self.target_rate_hz
        if self.frame_wire(n) > per_frame:
            rate = self.effective_budget / self.frame_wire(n)
        w = self.frame_wire(n)
        return FramePlan(features=n, rate_hz=rate, frame_wire_bytes=w, wire_bytes_per_s=w * rate)

    def features_now(self, now_s: float, wanted: int) -> int:
        """How many of ``wanted`` features fit in the tokens available at ``now_s``
        (0 = skip this frame), never more than the steady-state plan's count, so the
        frame rate, not the frame size, absorbs the pacing.
        Does not spend: call :meth:`commit` with the real size."""
        free = (self.link.available(now_s, "features") if self.link is not None
                else self.bucket.available(now_s))
        n = min(wanted, self._plan.features)
        while n >= self.min_features and self.frame_wire(n) > free:
            n -= 1
        return n if n >= self.min_features else 0

    def wait_s(self, now_s: float) -> float:
        """Seconds from ``now_s`` until a frame of the planned size fits (0: it fits now).
        A sender at exactly the planned rate sees a few ms of jitter push a third frame into
        some 1 s window; waiting this long (when short) keeps the rate instead of dropping."""
        need = self.frame_wire(self._plan.features)
        t = (self.link.next_time_for(now_s, "features", need) if self.link is not None
             else self.bucket.next_time_for(now_s, need))
        return max(0.0, t - now_s)

    def commit(self, now_s: float, payload_len: int) -> bool:
        """Spend the wire cost of an encoded payload; False (send nothing) if it does not
        fit — the caller must then drop the frame."""
        if self.link is not None:
            return self.link.try_send(now_s, "features", payload_len)
        return self.bucket.try_spend(now_s, wire_bytes(payload_len, mss=self.mss, tls=self.tls))


#: the streams that travel a vehicle-to-vehicle link (``protocol.keys.FleetKeys``)
LINK_STREAMS = ("features", "status", "coord")


class LinkBudget:
    """Every stream an agent sends to its neighbours inside one per-link budget.

    budget_bytes_per_s: the mission's ``link.budget_bytes_per_s`` (wire bytes per second on
    each directed vehicle link, overhead included); overhead_bytes_per_s: what the sender
    puts on the link without publishing (keep-alives, TCP ACKs of incoming messages:
    :meth:`agent_overhead`); control_bytes_per_s: the reserve kept free of feature frames
    for the status and coordination streams. The sum of everything spent in any window of
    ``window_s`` seconds (on the wire: with jitter up to ``guard_s``) is at most
    ``(budget - overhead) * window_s``.

    Thread-safe (the agent's vision thread sends frames, its control loop status and
    coordination). Times are seconds on one monotonic clock; a caller whose clock reading
    raced another thread's is clamped to the newest time seen.
    """

    def __init__(self, budget_bytes_per_s: float, *, control_bytes_per_s: float,
                 overhead_bytes_per_s: float = 0.0, window_s: float = 1.0,
                 guard_s: float = 0.1, mss: int = DEFAULT_MSS, tls: bool = True) -> None:
        if control_bytes_per_s < 0 or overhead_bytes_per_s < 0:
            raise ValueError("control and overhead rates must be >= 0")
        rate = float(budget_bytes_per_s) - float(overhead_bytes_per_s)
        if rate <= float(control_bytes_per_s):
            raise ValueError(
                f"link budget {budget_bytes_per_s:.0f} B/s leaves nothing for features after "
                f"{overhead_bytes_per_s:.0f} B/s overhead and {control_bytes_per_s:.0f} B/s "
                "of control reserve")
        self.budget_bytes_per_s = float(budget_bytes_per_s)
        self.overhead_bytes_per_s = float(overhead_bytes_per_s)
        self.control_bytes_per_s = float(control_bytes_per_s)
        self.window_s = float(window_s)
        self.guard_s = float(guard_s)
        self.mss = int(mss)
        self.tls = bool(tls)
        self.bucket = TokenBucket(rate * window_s, window_s, guard_s)
        self.reserve_bytes = self.control_bytes_per_s * self.window_s
        #: the feature stream's share (B/s): what the frame planner plans with
        self.feature_bytes_per_s = rate - self.control_bytes_per_s
        #: estimated wire bytes spent and messages refused, per stream
        self.sent_bytes: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._last = -math.inf

    @staticmethod
    def agent_overhead(incoming_msgs_per_s: float, tls: bool = True,
                       lease_ms: float = 10_000.0) -> float:
        """Bytes/s a sender emits on a link without publishing: keep-alives (at the link
        lease ``lease_ms``) and one TCP ACK per message received from the neighbour (upper
        bound; delayed ACKs and piggy-backing on data make it less)."""
        return keepalive_bytes_per_s(tls, lease_ms) \
            + float(incoming_msgs_per_s) * TCPIP_HEADER_BYTES

    def _now(self, now_s: float) -> float:
        self._last = max(self._last, float(now_s))
        return self._last

    def _free(self, now_s: float, stream: str) -> float:
        free = self.bucket.available(now_s)
        return free - self.reserve_bytes if stream == "features" else free

    def available(self, now_s: float, stream: str) -> float:
        """Wire bytes ``stream`` may spend at ``now_s``."""
        with self._lock:
            return self._free(self._now(now_s), stream)

    def next_time_for(self, now_s: float, stream: str, nbytes: int) -> float:
        """Earliest time >= now_s at which ``nbytes`` wire bytes of ``stream`` fit (inf:
        never)."""
        extra = self.reserve_bytes if stream == "features" else 0.0
        with self._lock:
            return self.bucket.next_time_for(self._now(now_s), int(math.ceil(nbytes + extra)))

    def wire(self, payload_len: int) -> int:
        """Estimated wire bytes of one put of ``payload_len`` bytes on this link."""
        return wire_bytes(payload_len, mss=self.mss, tls=self.tls)

    def try_send(self, now_s: float, stream: str, payload_len: int) -> bool:
        """Spend the wire cost of a ``payload_len``-byte put on ``stream`` if it fits now;
        False (send nothing now, counted in :attr:`refused`) otherwise."""
        if stream not in LINK_STREAMS:
            raise ValueError(f"{stream!r} is not a vehicle-link stream {LINK_STREAMS}")
        cost = self.wire(payload_len)
        with self._lock:
            now = self._now(now_s)
            if cost > self._free(now, stream) or not self.bucket.try_spend(now, cost):
                self.refused[stream] += 1
                return False
            self.sent_bytes[stream] += cost
            return True


@dataclass(frozen=True)
class DeltaPlan:
    """Steady-state plan of the keyframe + tracked-delta wire form: keyframes of
    ``keyframe_features`` (``keyframe_wire_bytes`` each) every ``keyframe_every`` frames,
    deltas of at most ``delta_features`` features and ``delta_payload_bytes`` payload bytes
    (``delta_wire_bytes`` on the wire) between them, at ``rate_hz``. ``mean_wire_bytes_per_s``
    (over a keyframe period) and ``window_wire_bytes`` (the worst window of each of the
    planned windows) at those caps; ``expected_features`` the mean features per frame of
    the planning model (:class:`DeltaRatePlanner`)."""

    keyframe_features: int
    keyframe_wire_bytes: int
    delta_features: int
    delta_payload_bytes: int
    delta_wire_bytes: int
    keyframe_every: int
    rate_hz: float
    mean_wire_bytes_per_s: float
    window_wire_bytes: tuple[float, ...]
    expected_features: float


def frames_in_window(window_s: float, rate_hz: float) -> int:
    """Most frames sent every ``1 / rate_hz`` s that fall in one half-open window of
    ``window_s`` seconds (the token bucket's window: a spend leaves it exactly
    ``window_s`` later)."""
    return max(1, math.ceil(window_s * rate_hz - 1e-9))


def worst_window_bytes(keyframe_b: float, delta_b: float, frames: int, every: int) -> float:
    """Bytes of the worst run of ``frames`` consecutive frames when every ``every``-th frame
    is a keyframe of ``keyframe_b`` bytes and the others deltas of ``delta_b`` bytes."""
    nk = min(frames, math.ceil(frames / every))
    return nk * keyframe_b + (frames - nk) * delta_b


class DeltaRatePlanner:
    """Keyframe and delta sizes planned together (the delta form's planner).

    ``base``: the full form's :class:`FeatureRatePlanner` of the same stream (its bucket or
    link budget is spent, its steady-state plan is the target, or ``target_bytes_per_s``
    when less): the delta form may spend no more than that, as a mean over a keyframe period
    and in the worst window of ``window_s`` (``base``'s window), **and** fit the worst window
    of the bucket's guarded window (what the link budget enforces). All at once:

        mean:   rate * (K + (P - 1) D) / P                 <= target (bytes per second)
        window: worst_window_bytes(K, D, m, P)             <= target * window_s
                                                              (m frames in the window)
        link:   worst_window_bytes(K, D, m_guarded, P)     <= the bucket's capacity

    (K, D: keyframe and delta wire bytes, P: ``keyframe_every``). Among the keyframe sizes
    ``min_features..max_features`` it picks the one whose deltas carry the most features
    per frame under the planning model: a delta tracks ``track_fraction`` of its keyframe's
    features at ``delta_bytes(n_keyframe, tracks, 0)`` and fills the rest of its bytes
    with new features (``delta_bytes(n_keyframe, tracks, new)``: payload bytes, an upper
    bound), never more features than its keyframe. The sender fills each delta to the
    planned byte cap with its real encoding, so the plan's bytes hold whatever the tracking.

    Per frame, :meth:`keyframe_now` and :meth:`delta_bytes_now` trim to the tokens actually
    available (a keyframe forced early by lost tracks, status messages of the same link):
    the link's, and the target's over the last ``window_s`` of this stream's own spends.
    """

    def __init__(self, base: FeatureRatePlanner, *, keyframe_bytes: Callable[[int], int],
                 delta_bytes: Callable[[int, int, int], int], keyframe_every: int = 4,
                 max_features: int = 400, min_features: int | None = None,
                 track_fraction: float = 0.6, target_bytes_per_s: float | None = None) -> None:
        if keyframe_every < 1 or not 0.0 <= track_fraction <= 1.0:
            raise ValueError("need keyframe_every >= 1 and 0 <= track_fraction <= 1")
        self.base = base
        self.keyframe_bytes = keyframe_bytes
        self.delta_bytes = delta_bytes
        self.keyframe_every = int(keyframe_every)
        self.max_features = int(max_features)
        self.min_features = base.min_features if min_features is None else int(min_features)
        self.track_fraction = float(track_fraction)
        full = base.plan().wire_bytes_per_s
        #: what the stream may spend per second (mean and per window): the full form's
        #: plan, or less (``target_bytes_per_s``)
        self.target_bytes_per_s = full if target_bytes_per_s is None \
            else min(full, float(target_bytes_per_s))
        #: this stream's own spends against the target window (a keyframe forced early, by
        #: lost tracks or a lost keyframe, must not make any ``window_s`` window exceed it)
        self.target_bucket = TokenBucket(self.target_bytes_per_s * base.window_s, base.window_s)
        self._plan = self._compute_plan()

    def plan(self) -> DeltaPlan:
        """The plan (class docstring; computed once)."""
        return self._plan

    def wire(self, payload_len: int) -> int:
        """Wire bytes of one put of ``payload_len`` bytes on this stream."""
        return wire_bytes(int(payload_len), mss=self.base.mss, tls=self.base.tls)

    def _payload_for(self, wire_cap: float) -> int:
        """Largest payload whose wire bytes are <= ``wire_cap`` (0: none)."""
        lo, hi = 0, max(0, int(wire_cap))
        if self.wire(0) > wire_cap:
            return 0
        while lo < hi:  # wire() is monotonic
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if self.wire(mid) <= wire_cap else (lo, mid - 1)
        return lo

    def _windows(self) -> list[tuple[int, float]]:
        """(frames, byte cap) of the planned windows (class docstring)."""
        rate, b = self.base.plan().rate_hz, self.base
        return [(frames_in_window(b.window_s, rate), self.target_bytes_per_s * b.window_s),
                (frames_in_window(b.window_s + b.guard_s, rate), b.budget * b.window_s)]

    def _compute_plan(self) -> DeltaPlan:
        """The plan (class docstring); the smallest keyframe when none fits."""
        full = self.base.plan()
        rate, P = full.rate_hz, self.keyframe_every
        windows = self._windows()
        best: DeltaPlan | None = None
        for k in range(self.min_features, self.max_features + 1):
            kw = self.wire(self.keyframe_bytes(k))
            target = self.target_bytes_per_s
            caps = [target * P / rate - kw if P == 1 else (target * P / rate - kw) / (P - 1)]
            ok = P > 1 or kw * rate <= target
            for m, cap in windows:
                nk = min(m, math.ceil(m / P))
                if m > nk:
                    caps.append((cap - nk * kw) / (m - nk))
                ok = ok and nk * kw <= cap
            dw = min(caps)
            db = self._payload_for(dw)
            tracks = min(k, int(self.track_fraction * k))
            if not ok or db <= 0 or self.delta_bytes(k, tracks, 0) > db:
                if best is None and k == self.min_features:
                    best = DeltaPlan(k, kw, 0, 0, 0, P, rate, kw * rate / P,
                                     tuple(float(kw) for _ in windows), k / P)
                continue
            new = 0
            while tracks + new < k and self.delta_bytes(k, tracks, new + 1) <= db:
                new += 1
            expected = (k + (P - 1) * (tracks + new)) / P
            if best is None or expected > best.expected_features + 1e-9 or best.delta_features == 0:
                best = DeltaPlan(k, kw, k, db, self.wire(db), P, rate,
                                 rate * (kw + (P - 1) * self.wire(db)) / P,
                                 tuple(worst_window_bytes(kw, self.wire(db), m, P)
                                       for m, _ in windows), expected)
        assert best is not None
        return best

    def keyframe_now(self, now_s: float) -> int:
        """Features of a keyframe sent at ``now_s``: the plan's, fewer when the tokens
        available are short (0: none fits; below ``min_features`` counts as none)."""
        free = self._free(now_s)
        n = self._plan.keyframe_features
        while n >= self.min_features and self.wire(self.keyframe_bytes(n)) > free:
            n -= 1
        return n if n >= self.min_features else 0

    def delta_bytes_now(self, now_s: float) -> int:
        """Payload bytes a delta sent at ``now_s`` may take: the plan's, fewer when the
        tokens available are short (0: none fits)."""
        return min(self._plan.delta_payload_bytes, self._payload_for(self._free(now_s)))

    def _free(self, now_s: float) -> float:
        b = self.base
        free = b.link.available(now_s, "features") if b.link is not None \
            else b.bucket.available(now_s)
        return min(free, self.target_bucket.available(now_s))

    def commit(self, now_s: float, payload_len: int) -> bool:
        """As :meth:`FeatureRatePlanner.commit` (the same bucket or link budget), and
        within the target window; False: send nothing."""
        cost = self.wire(payload_len)
        if cost > self.target_bucket.available(now_s) or not self.base.commit(now_s,
                                                                              payload_len):
            return False
        return self.target_bucket.try_spend(now_s, cost)
