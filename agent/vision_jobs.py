"""What goes between the vision pump and the vision engine (``agent.vision_link``,
``agent.vision_engine``, ``agent.vision_worker``): jobs, results, the engine's
configuration, and the counters both sides keep. Light: numpy and protocol only, so that
the agent process that only pumps never loads OpenCV or the compiled kernels."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from agent.types import NeighbourFix
from protocol.camera import Frame
from protocol.feature_frame import FeatureFrame


class VisionStats:
    """Counters (``frames``, ``sent``, ``skipped``, ``received``, ``fixes``, ``no_pose``,
    ``fail_<reason>``, ...) and stage timings (``*_ms``: exponential averages of wall
    milliseconds) of the vision link, recorded in the agent's status log. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, float] = {"frames": 0, "sent": 0, "skipped": 0,
                                          "received": 0, "fixes": 0, "no_pose": 0}

    def add(self, name: str, n: float = 1) -> None:
        """Add ``n`` to counter ``name`` (created at 0)."""
        with self._lock:
            self._values[name] = self._values.get(name, 0) + n

    def set(self, name: str, value: float) -> None:
        """Set ``name`` to ``value``."""
        with self._lock:
            self._values[name] = value

    def average(self, name: str, value: float) -> None:
        """Fold ``value`` into the exponential average ``name`` (weight 0.1; 1 dp)."""
        with self._lock:
            old = self._values.get(name)
            self._values[name] = round(value if old is None else 0.9 * old + 0.1 * value, 1)

    def snapshot(self) -> dict[str, float]:
        """A copy of every value."""
        with self._lock:
            return dict(self._values)

    @staticmethod
    def delta(new: dict[str, float], old: dict[str, float]) -> dict[str, float]:
        """What changed from snapshot ``old`` to ``new``: counters as increments, ``*_ms``
        averages as their new values (the form :meth:`merge` takes)."""
        out: dict[str, float] = {}
        for k, v in new.items():
            if k.endswith("_ms"):
                if old.get(k) != v:
                    out[k] = v
            elif v != old.get(k, 0):
                out[k] = v - old.get(k, 0)
        return out

    def merge(self, delta: dict[str, float]) -> None:
        """Apply a :meth:`delta` taken elsewhere (another process's stats)."""
        with self._lock:
            for k, v in delta.items():
                if k.endswith("_ms"):
                    self._values[k] = v
                else:
                    self._values[k] = self._values.get(k, 0) + v


class StageCpu:
    """CPU seconds spent per named stage (thread CPU time, ``time.thread_time``), summed
    since start. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._s: dict[str, float] = {}

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` of CPU time to stage ``name``."""
        with self._lock:
            self._s[name] = self._s.get(name, 0.0) + seconds

    @contextmanager
    def measure(self, name: str) -> Iterator[None]:
        """Count the calling thread's CPU time inside the block as stage ``name``."""
        t0 = time.thread_time()
        try:
            yield
        finally:
            self.add(name, time.thread_time() - t0)

    def snapshot(self) -> dict[str, float]:
        """Seconds per stage (copy)."""
        with self._lock:
            return dict(self._s)


@dataclass(frozen=True)
class EngineConfig:
    """What the engine needs of the mission: this vehicle's id and camera (``K`` (3, 3) px
    row-major as 9 floats, ``mount_pitch_deg``), the flight altitude (m, for the warm-up
    problem), the size of the own feature set kept for matching, and the camera mounts
    (deg below the horizon) of every vehicle whose frames can reach this one (the warm-up
    runs the estimator for each; default: a downward and a forward camera), and the wire
    form of the own frames (mission ``link.feature_wire``: ``full`` | ``delta``)."""

    vehicle_id: int
    K: tuple[float, ...]
    mount_pitch_deg: float
    flight_altitude_m: float
    max_features: int = 500
    mounts_deg: tuple[float, ...] = (90.0, 0.0)
    feature_wire: str = "full"


@dataclass(frozen=True)
class FrameJob:
    """An own frame to extract: ``t_s`` its capture time on the host clock, ``altitude_m``
    the altitude above ground then (NaN unknown), ``send_features`` how many features the
    budget lets the frame carry (0: extract for matching only; fewer than ``send_min``
    available: nothing sent), ``sequence`` the number the feature frame gets if sent.
    Delta wire form (``send_features``: a keyframe's features): ``delta_features`` the
    features a delta may carry, ``delta_bytes`` its payload bytes at most (None: no cap;
    ``protocol.budget.DeltaRatePlanner``), ``previous_sequence`` the last frame the link
    sent and ``sent_keyframe_id`` the newest keyframe it sent (0: none)."""

    frame: Frame
    t_s: float
    altitude_m: float
    send_features: int
    sequence: int
    send_min: int = 20
    delta_features: int = 0
    previous_sequence: int = 0
    sent_keyframe_id: int = 0
    delta_bytes: int | None = None


@dataclass(frozen=True)
class NeighbourJob:
    """A decoded, sender-checked feature frame of neighbour ``j``."""

    j: int
    frame: FeatureFrame


@dataclass(frozen=True)
class FrameResult:
    """The encoded feature frame to publish (None: nothing to send), its sequence, and
    (delta wire form) the keyframe id it is (0: a delta or a plain frame)."""

    payload: bytes | None
    sequence: int
    keyframe_id: int = 0


@dataclass(frozen=True)
class FixResult:
    """A neighbour fix (None: no trustworthy pose) with the own and neighbour frame stamps
    (µs) it came from."""

    j: int
    fix: NeighbourFix | None
    own_stamp_us: int
    nb_stamp_us: int
