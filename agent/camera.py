"""The camera seam: the :class:`Camera` protocol every camera (simulated or real) implements
for the agent. Frames are ``protocol.camera.Frame`` (frames and units: ``protocol.geometry``);
the simulator's camera over Zenoh is ``agent.sim_camera.ZenohCamera``;
:class:`FrozenFrameCheck` tells a frozen camera's repeated frames from live ones."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from protocol.camera import Frame


class Camera(Protocol):
    """A source of frames for one vehicle. The simulator and real cameras implement it."""

    def latest(self) -> Frame | None:
        """The newest frame not yet returned, or None if there is none."""
        ...

    def close(self) -> None:
        """Release resources (sessions, devices)."""
        ...


@runtime_checkable
class NotifyingCamera(Camera, Protocol):
    """A :class:`Camera` that tells a listener when a new frame is there, so the vision
    pump sleeps until then instead of polling (``agent.vision_link.VisionLink``)."""

    def set_listener(self, fn: Callable[[], None] | None) -> None:
        """Call ``fn()`` (quick, thread-safe) after each new frame; None: no listener."""
        ...


class FrozenFrameCheck:
    """Tells a frozen camera's frames from live ones: a frame whose pixels are byte-identical
    to the previous frame's while the attitude it carries (the IMU's roll, pitch, yaw at
    capture) differs by more than ``attitude_eps_rad`` cannot be a live picture: a live
    sensor's noise alone changes pixels, and a moved camera changes the view. A driver
    that keeps handing out its last buffer looks like this (issue 18: a frozen camera's
    stale views, matched against live neighbours, pulled a triangle from 1 % to 10 %
    formation error in 5 s). Pure: feed it every frame in order (:meth:`frozen`)."""

    def __init__(self, attitude_eps_rad: float = 1e-5) -> None:
        self.attitude_eps_rad = float(attitude_eps_rad)
        self._last: Frame | None = None
        self.frozen_frames = 0  # frames judged frozen so far

    def frozen(self, frame: Frame) -> bool:
        """Whether ``frame`` repeats the previous frame's pixels although the vehicle's
        attitude changed since it (each frame is compared with the one before it)."""
        prev, self._last = self._last, frame
        if prev is None or prev.image.shape != frame.image.shape or prev.image.size == 0:
            return False
        turned = max(abs(frame.roll_rad - prev.roll_rad), abs(frame.pitch_rad - prev.pitch_rad),
                     abs(frame.yaw_rad - prev.yaw_rad)) > self.attitude_eps_rad
        if turned and np.array_equal(prev.image, frame.image):
            self.frozen_frames += 1
            return True
        return False
