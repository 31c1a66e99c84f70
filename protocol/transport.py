"""Zenoh transport adapter: publishers/subscribers per stream with QoS, liveliness, faults.

The agent, ground and profiler talk to :class:`ZenohTransport` (or anything with the same
methods: see :class:`Transport`), never to ``zenoh`` directly. Sessions are opened from
:class:`protocol.zenoh_config.ZenohSettings` (peer mode, multicast scouting and shared
memory off by default) and are always closed: use ``with ZenohTransport(s) as t:``.

Zenoh callbacks run on Zenoh threads and hold the GIL, so the subscriber callback only
copies the payload into a bounded :class:`Inbox` (oldest dropped when full, counted).

Fault injection (tests, soak runs): per subscribed stream, a drop probability and an added
latency (+ uniform jitter) applied on the receiving side, i.e. per directed link.

Processes that hold a session must start children with the ``spawn`` start method
(:func:`mp_context`): a fork with an open session hangs.
"""

from __future__ import annotations

import heapq
import itertools
import multiprocessing
import queue
import random
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from protocol.keys import FleetKeys
from protocol.zenoh_config import ZenohSettings, open_session


def mp_context() -> Any:
    """The multiprocessing context to use next to an open Zenoh session (``spawn``)."""
    return multiprocessing.get_context("spawn")


@dataclass(frozen=True)
class QoS:
    """Per-stream publisher QoS. priority: zenoh.Priority name; congestion: ``drop`` (newest
    data wins, for periodic streams) or ``block`` (commands); express: no batching."""

    priority: str = "DATA"
    congestion: str = "drop"
    express: bool = False


#: QoS by the last chunk of the key expression
STREAM_QOS: dict[str, QoS] = {
    "features": QoS("DATA", "drop", False),
    "status": QoS("DATA_HIGH", "drop", False),
    "coord": QoS("INTERACTIVE_LOW", "block", True),
    "ack": QoS("INTERACTIVE_HIGH", "block", True),
    "cmd": QoS("INTERACTIVE_HIGH", "block", True),
}


def qos_for_key(key: str) -> QoS:
    return STREAM_QOS.get(FleetKeys.stream_of(key), QoS())


@dataclass(frozen=True)
class FaultSpec:
    """Receive-side fault injection: drop with ``drop_prob``; deliver the rest after
    ``latency_s`` + U(0, ``jitter_s``) seconds."""

    drop_prob: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.drop_prob <= 1.0:
            raise ValueError("drop_prob must be in [0, 1]")
        if self.latency_s < 0 or self.jitter_s < 0:
            raise ValueError("latency_s and jitter_s must be >= 0")


@dataclass(frozen=True)
class Received:
    """One received sample: ``key`` expression, raw ``payload``, local receive time
    (``time.monotonic()`` seconds, after any injected latency)."""

    key: str
    payload: bytes
    recv_time_s: float


class Inbox:
    """Bounded queue of :class:`Received`; when full the oldest item is dropped and
    counted in ``overflow``. Counters: ``received``, ``dropped_fault``, ``overflow``.
    A listener (:meth:`set_listener`) is told after each item is queued, so a consumer can
    sleep until something arrives instead of polling."""

    def __init__(self, maxsize: int = 64) -> None:
        self._q: queue.Queue[Received] = queue.Queue(maxsize=maxsize)
        self._lock = threading.Lock()
        self.received = 0
        self.received_bytes = 0
        self.dropped_fault = 0
        self.overflow = 0
        self._subscriber: zenoh.Subscriber[None] | None = None  # for unsubscribe
        self._listener: Callable[[], None] | None = None

    def set_listener(self, fn: Callable[[], None] | None) -> None:
        """Call ``fn()`` after each queued item (None: no listener). It runs on the
        delivering thread (a Zenoh callback thread): it must be quick and thread-safe,
        e.g. ``threading.Event.set``."""
        self._listener = fn

    def _put(self, item: Received) -> None:
        with self._lock:
            self.received += 1
            self.received_bytes += len(item.payload)
            while True:
                try:
                    self._q.put_nowait(item)
                    break
                except queue.Full:
                    try:
                        self._q.get_nowait()
                        self.overflow += 1
                    except queue.Empty:
                        pass
        fn = self._listener
        if fn is not None:
            fn()

    def get(self, timeout: float | None = None) -> Received | None:
        """Next item, waiting up to ``timeout`` s (None: block); None on timeout."""
        try:
            return self._q.get(timeout=timeout) if timeout != 0 else self._q.get_nowait()
        except queue.Empty:
            return None

    def drain(self) -> list[Received]:
        """Every queued item, oldest first, without waiting."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out

    def qsize(self) -> int:
        return self._q.qsize()


class Presence:
    """Set of live liveliness-token keys under a key expression (kept current by Zenoh)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self.events: list[tuple[float, str, bool]] = []

    def _update(self, key: str, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(key)
            self.events.append((time.monotonic(), key, alive))

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)


class _DelayLine:
    """One timer thread delivering delayed items in time order."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._cv = threading.Condition()
        self._count = itertools.count()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="zenoh-delay", daemon=True)
        self._thread.start()

    def schedule(self, at: float, fn: Callable[[], None]) -> None:
        with self._cv:
            heapq.heappush(self._heap, (at, next(self._count), fn))
            self._cv.notify()

    def _run(self) -> None:
        with self._cv:
            while not self._stop:
                if not self._heap:
                    self._cv.wait()
                    continue
                at = self._heap[0][0]
                now = time.monotonic()
                if at > now:
                    self._cv.wait(at - now)
                    continue
                _, _, fn = heapq.heappop(self._heap)
                self._cv.release()
                try:
                    fn()
                finally:
                    self._cv.acquire()

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=2.0)


class Transport(Protocol):
    """What agents need from a transport (ZenohTransport implements it)."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key: str, *, maxsize: int = 64,
                  faults: FaultSpec | None = None) -> Inbox: ...

    def unsubscribe(self, inbox: Inbox) -> None: ...

    def query(self, key: str, *, timeout_s: float = 3.0) -> list[Received]: ...

    def declare_token(self, key: str) -> None: ...

    def declare_publishers(self, keys: Sequence[str]) -> None: ...

    def watch_presence(self, key_expr: str) -> Presence: ...

    def close(self) -> None: ...


class ZenohTransport:
    """A Zenoh session with cached per-key publishers (QoS from :data:`STREAM_QOS`),
    queue-backed subscribers with optional fault injection, liveliness tokens kept alive
    for the session's life, and sent/received byte counters per key."""

    def __init__(self, settings: ZenohSettings | None = None, *,
                 faults: dict[str, FaultSpec] | None = None, seed: int = 0) -> None:
        self._zenoh = zenoh
        self.settings = settings or ZenohSettings()
        self._faults = dict(faults or {})
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self._session = open_session(self.settings)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber[None]] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._delay: _DelayLine | None = None
        self._lock = threading.Lock()
        self.sent_messages: dict[str, int] = {}
        self.sent_bytes: dict[str, int] = {}
        self._closed = False

    # -- context manager
    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The underlying ``zenoh.Session`` (for the profiler's wildcard subscriptions)."""
        return self._session

    def zid(self) -> str:
        return str(self._session.zid())

    # -- publishing
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            z = self._zenoh
            q = qos_for_key(key)
            pub = self._session.declare_publisher(
                key,
                priority=getattr(z.Priority, q.priority),
                congestion_control=(z.CongestionControl.BLOCK if q.congestion == "block"
                                    else z.CongestionControl.DROP),
                express=q.express,
            )
            self._publishers[key] = pub
        return pub

    def declare_publishers(self, keys: Sequence[str]) -> None:
        """Declare the publishers of ``keys`` now rather than on first use: declarations
        made before a peer's session opens reach it in one batch (``dial_order`` in
        ``deploy.multihost``), later ones one TLS record each, with the peer's replies."""
        for key in keys:
            self._publisher(key)

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` (declares the publisher on first use)."""
        if self._closed:
            raise RuntimeError("transport is closed")
        self._publisher(key).put(bytes(payload))
        with self._lock:
            self.sent_messages[key] = self.sent_messages.get(key, 0) + 1
            self.sent_bytes[key] = self.sent_bytes.get(key, 0) + len(payload)

    def has_subscribers(self, key: str) -> bool:
        """True when some subscriber currently matches ``key`` (nothing is sent otherwise)."""
        try:
            # zenoh-python's stub types matching_status as bool; it is a MatchingStatus
            status: Any = self._publisher(key).matching_status
            return bool(status.matching)
        except Exception:
            return True

    # -- subscribing
    def _fault_for(self, key: str, explicit: FaultSpec | None) -> FaultSpec | None:
        if explicit is not None:
            return explicit
        return self._faults.get(key) or self._faults.get(FleetKeys.stream_of(key))

    def subscribe(self, key: str, *, maxsize: int = 64,
                  faults: FaultSpec | None = None) -> Inbox:
        """Subscribe to ``key`` (may be a wildcard); samples land in the returned inbox.
        ``faults`` (or the transport's per-key/per-stream default) is applied here."""
        inbox = Inbox(maxsize)
        spec = self._fault_for(key, faults)
        if spec is not None and (spec.latency_s > 0 or spec.jitter_s > 0) and self._delay is None:
            self._delay = _DelayLine()
        put_kind = self._zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != put_kind:
                return
            item = Received(str(sample.key_expr), sample.payload.to_bytes(), time.monotonic())
            if spec is None:
                inbox._put(item)
                return
            with self._rng_lock:
                drop = self._rng.random() < spec.drop_prob
                extra = spec.latency_s + (self._rng.random() * spec.jitter_s
                                          if spec.jitter_s else 0.0)
            if drop:
                with inbox._lock:
                    inbox.dropped_fault += 1
                return
            if extra <= 0 or self._delay is None:
                inbox._put(item)
                return
            at = item.recv_time_s + extra
            self._delay.schedule(at, lambda: inbox._put(
                Received(item.key, item.payload, time.monotonic())))

        sub = self._session.declare_subscriber(key, on_sample)
        self._subscribers.append(sub)
        inbox._subscriber = sub
        return inbox

    def unsubscribe(self, inbox: Inbox) -> None:
        """Undeclare the subscriber behind ``inbox`` (from :meth:`subscribe`): the publisher
        stops sending to this session and the inbox receives nothing more. Unknown or
        already-unsubscribed inboxes are ignored."""
        sub, inbox._subscriber = inbox._subscriber, None
        if sub is None or self._closed:
            return
        try:
            self._subscribers.remove(sub)
        except ValueError:
            pass
        try:
            sub.undeclare()
        except Exception:  # a session closing underneath: nothing left to undeclare
            pass

    # -- queries
    def query(self, key: str, *, timeout_s: float = 3.0) -> list[Received]:
        """Ask the queryables matching ``key`` and wait up to ``timeout_s`` for their
        replies; returns the successful ones (error replies are skipped). Blocking: call it
        from a worker thread, never from an event loop."""
        if self._closed:
            raise RuntimeError("transport is closed")
        out = []
        for reply in self._session.get(key, timeout=timeout_s):
            ok = reply.ok
            if ok is None:
                continue
            out.append(Received(str(ok.key_expr), ok.payload.to_bytes(), time.monotonic()))
        return out

    # -- presence
    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on ``key``, held until :meth:`close`."""
        self._tokens.append(self._session.liveliness().declare_token(key))

    def watch_presence(self, key_expr: str) -> Presence:
        """Track liveliness tokens matching ``key_expr`` (including ones already alive)."""
        presence = Presence()
        put_kind = self._zenoh.SampleKind.PUT

        def on_token(sample: zenoh.Sample) -> None:
            presence._update(str(sample.key_expr), sample.kind == put_kind)

        self._subscribers.append(
            self._session.liveliness().declare_subscriber(key_expr, on_token, history=True))
        return presence

    # -- teardown
    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        entities: list[zenoh.LivelinessToken | zenoh.Subscriber[None] | zenoh.Publisher] = [
            *self._tokens, *self._subscribers, *self._publishers.values()]
        for ent in entities:
            try:
                ent.undeclare()
            except Exception:  # already gone with a closing session
                pass
        self._tokens.clear()
        self._subscribers.clear()
        self._publishers.clear()
        try:
            self._session.close()
        finally:
            if self._delay is not None:
                self._delay.close()
