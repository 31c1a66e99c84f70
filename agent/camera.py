"""The camera seam: the :class:`Camera` protocol every camera (simulated or real) implements
for the agent. Frames are ``protocol.camera.Frame`` (frames and units: ``protocol.geometry``);
the simulator's camera over Zenoh is ``agent.sim_camera.ZenohCamera``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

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
