"""The agent's seam to the simulator: a :class:`agent.camera.Camera` fed over Zenoh, and the
simulation clock. Both subscribe to sim-only keys (``FleetKeys.sim_camera``,
``FleetKeys.sim_clock``; wire forms in ``protocol.camera``) on a Zenoh session; the Zenoh
callbacks only decode and store (they run on Zenoh threads).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable

import zenoh

from protocol.camera import Frame, decode_frame, decode_vehicle_clock
from protocol.errors import DecodeError, RejectCounter
from protocol.keys import FleetKeys


class ZenohCamera:
    """Frames of one simulated camera (``vehicle_id``, ``camera_id``) from a Zenoh session.

    Implements :class:`agent.camera.NotifyingCamera`: :meth:`latest` returns the newest
    frame not yet returned (older undelivered frames are dropped and counted in
    ``dropped``); a listener hears of each new frame.
    Malformed messages are counted in ``rejects`` and ignored.
    """

    def __init__(self, session: zenoh.Session, keys: FleetKeys, vehicle_id: int,
                 camera_id: int = 0) -> None:
        self.vehicle_id = int(vehicle_id)
        self.camera_id = int(camera_id)
        self.rejects = RejectCounter()
        self.received = 0
        self.dropped = 0
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._frame: Frame | None = None
        self._listener: Callable[[], None] | None = None
        self._sub = session.declare_subscriber(keys.sim_camera(vehicle_id, camera_id),
                                               self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frame = decode_frame(bytes(sample.payload.to_bytes()))
            if frame.vehicle_id != self.vehicle_id or frame.camera_id != self.camera_id:
                raise DecodeError("mismatch", "frame for another camera")
        except DecodeError as exc:
            self.rejects.add("sim_camera", exc.reason)
            return
        with self._cond:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.received += 1
            self._cond.notify_all()
        fn = self._listener
        if fn is not None:
            fn()

    def set_listener(self, fn: Callable[[], None] | None) -> None:
        """Call ``fn()`` after each new frame (on the Zenoh thread; quick, thread-safe),
        making this an ``agent.camera.NotifyingCamera``; None: no listener."""
        self._listener = fn

    def latest(self) -> Frame | None:
        """The newest frame not yet returned, or None."""
        with self._lock:
            f, self._frame = self._frame, None
            return f

    def wait(self, timeout_s: float) -> Frame | None:
        """Block up to ``timeout_s`` (wall seconds) for a new frame; None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            f, self._frame = self._frame, None
            return f

    def close(self) -> None:
        """Undeclare the subscriber (a closing session may have done it already)."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()


class SimClock:
    """The simulator's clock as last published (sim microseconds, achieved RTF); with
    ``vehicle_id``, that vehicle computer's own clock (sim time plus the clock error the
    simulator gives it, ``sim.clock_offset_s``): what a real vehicle's clock would read."""

    def __init__(self, session: zenoh.Session, keys: FleetKeys,
                 vehicle_id: int | None = None) -> None:
        self.rejects = RejectCounter()
        self.vehicle_id = vehicle_id
        self._lock = threading.Lock()
        self._t_us: int | None = None
        self._rtf = 0.0
        self._speed = 1.0
        self._wall = 0.0
        self._sub = session.declare_subscriber(keys.sim_clock, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            t_us, rtf, speed = decode_vehicle_clock(bytes(sample.payload.to_bytes()),
                                                    self.vehicle_id or 0)
        except DecodeError as exc:
            self.rejects.add("sim_clock", exc.reason)
            return
        with self._lock:
            self._t_us, self._rtf, self._speed = t_us, rtf, speed
            self._wall = time.monotonic()

    #: extrapolate at most this long past the last tick (wall s): a stalled simulator
    #: stops the agent's clock too (no timer runs out while physics stands still, and the
    #: clock never steps back when the ticks resume)
    MAX_EXTRAPOLATION_S = 1.0

    def now_us(self) -> int | None:
        """Sim time (µs) extrapolated from the last tick at the rate the simulator achieves
        (its reported real-time factor, at most the nominal speed; the nominal speed while
        that is not known yet), for at most :attr:`MAX_EXTRAPOLATION_S` (None before a
        tick)."""
        with self._lock:
            if self._t_us is None:
                return None
            dt = min(time.monotonic() - self._wall, self.MAX_EXTRAPOLATION_S)
            return self._t_us + int(dt * self._rate() * 1e6)

    def _rate(self) -> float:
        rate = self._speed
        if 0.3 * self._speed < self._rtf < self._speed:
            rate = self._rtf  # a slowed simulator: do not run ahead between ticks
        return rate

    def rate(self) -> float:
        """Simulated seconds per wall second :meth:`now_us` advances at between ticks."""
        with self._lock:
            return self._rate()

    @property
    def rtf(self) -> float:
        """The real-time factor the simulator last reported achieving."""
        with self._lock:
            return self._rtf

    def close(self) -> None:
        """Undeclare the subscriber (a closing session may have done it already)."""
        with contextlib.suppress(Exception):
            self._sub.undeclare()
