"""The one error every wire decoder raises, and the counters that record rejects."""

from __future__ import annotations

import threading
from collections import Counter


class DecodeError(ValueError):
    """A message was malformed, oversized, of the wrong version, non-finite or inconsistent.

    ``reason`` is a short machine-readable tag (``"oversized"``, ``"version"``, ``"nan"``,
    ``"schema"``, ...) used as the reject counter key; the message says what was wrong.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


class RejectCounter:
    """Thread-safe counts of rejected messages by (stream, reason). Zenoh callbacks run on
    Zenoh threads, so increments take a lock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[tuple[str, str]] = Counter()

    def add(self, stream: str, reason: str) -> None:
        with self._lock:
            self._counts[(stream, reason)] += 1

    def snapshot(self) -> dict[str, int]:
        """``{"stream/reason": count}`` copy."""
        with self._lock:
            return {f"{s}/{r}": c for (s, r), c in sorted(self._counts.items())}

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
