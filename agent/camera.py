"""The camera seam: the :class:`Camera` protocol every camera (simulated or real) implements
for the agent. Frames are ``protocol.camera.Frame`` (frames and units: ``protocol.geometry``);
the simulator's camera over Zenoh is ``agent.sim_camera.ZenohCamera``."""

from __future__ import annotations

from typing import Protocol

from protocol.camera import Frame


class Camera(Protocol):
    """A source of frames for one vehicle. The simulator and real cameras implement it."""

    def latest(self) -> Frame | None:
        """The newest frame not yet returned, or None if there is none."""
        ...

    def close(self) -> None:
        """Release resources (sessions, devices)."""
        ...
