"""The vision pump is event-driven: with a notifying camera it sleeps while nothing happens
(no 50 Hz polling), and wakes for a new own frame, a neighbour's feature frame or
:meth:`VisionLink.wake` (the host's stop)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from agent.camera import NotifyingCamera
from agent.shell import AgentShell
from agent.types import Telemetry
from agent.vision_link import VisionLink
from protocol.camera import Frame
from protocol.mission import load_mission
from protocol.transport import ZenohTransport


class HoverAutopilot:
    """Telemetry of a vehicle hovering at a known altitude (the link only reads it)."""

    url = "test://hover"

    def telemetry(self) -> Telemetry:
        return Telemetry(connected=True, healthy=True, in_air=True, altitude_m=20.0)


class SignallingCamera:
    """A camera whose frames the test hands in (:meth:`put`); it tells its listener, as
    the simulator's ``ZenohCamera`` does. Counts how often the pump looked."""

    def __init__(self) -> None:
        self._frame: Frame | None = None
        self._lock = threading.Lock()
        self._listener: Callable[[], None] | None = None
        self.looked = 0

    def put(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame
        if self._listener is not None:
            self._listener()

    def latest(self) -> Frame | None:
        with self._lock:
            self.looked += 1
            f, self._frame = self._frame, None
            return f

    def set_listener(self, fn: Callable[[], None] | None) -> None:
        self._listener = fn

    def close(self) -> None:
        return None


def _frame(stamp_us: int) -> Frame:
    K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])
    img = (np.random.default_rng(1).random((240, 320)) * 255).astype(np.uint8)
    return Frame(0, 0, stamp_us, img, K, 0.0, 0.0, 0.0, 90.0)


def _step_in_thread(link: VisionLink, wait_s: float) -> tuple[threading.Thread, list[bool]]:
    out: list[bool] = []
    th = threading.Thread(target=lambda: out.append(link.step(wait_s=wait_s)), daemon=True)
    th.start()
    return th, out


def test_pump_sleeps_until_a_source_has_news(
        zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    m = load_mission("triangle3")
    ta, tb = zenoh_pair
    cam = SignallingCamera()
    assert isinstance(cam, NotifyingCamera)
    shell = AgentShell(m, 0, ta, HoverAutopilot(), cam)
    link = VisionLink(shell.vision_port())  # inline engine: results come back at once
    link.start()
    assert link.up
    assert link.idle_wait_s == VisionLink.IDLE_WAIT_S
    while link.step(wait_s=0.0):  # settle: nothing left to do
        pass

    # nothing happens: one step sleeps its whole wait, having looked at the camera once
    looked = cam.looked
    th, out = _step_in_thread(link, 600.0)
    deadline = time.monotonic() + 30.0
    while cam.looked == looked and time.monotonic() < deadline:
        time.sleep(0.01)
    th.join(timeout=0.5)
    assert th.is_alive(), "the idle pump returned without news"
    assert cam.looked == looked + 1  # no polling meanwhile

    # a new own frame ends the sleep; the next step extracts it
    cam.put(_frame(1_000_000))
    th.join(timeout=60.0)
    assert not th.is_alive() and out == [False]
    assert link.step(wait_s=0.0)  # the frame is taken and extracted
    assert shell.vision_stats["frames"] == 1
    while link.step(wait_s=0.0):
        pass

    # a neighbour's feature frame (any payload) ends the sleep too
    th, out = _step_in_thread(link, 600.0)
    th.join(timeout=0.3)
    assert th.is_alive()
    n_before = shell.vision_stats["received"]
    tb.publish(shell.keys.features(1), b"\x9f\x01\x01not a frame")
    th.join(timeout=60.0)
    assert not th.is_alive()
    link.step(wait_s=0.0)
    assert shell.vision_stats["received"] == n_before + 1
    assert shell.rejects.total >= 1  # decoded, rejected and counted

    # the host's stop wakes its link (the shell's vision thread sets vision_link)
    shell.vision_link = link
    th, out = _step_in_thread(link, 600.0)
    th.join(timeout=0.3)
    assert th.is_alive()
    shell.stop()
    th.join(timeout=10.0)
    assert not th.is_alive()
    link.stop()


def test_a_camera_that_cannot_notify_keeps_the_polling_period(
        zenoh_pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    class PlainCamera:
        def latest(self) -> Frame | None:
            return None

        def close(self) -> None:
            return None

    m = load_mission("triangle3")
    shell = AgentShell(m, 0, zenoh_pair[0], HoverAutopilot(), PlainCamera())
    link = VisionLink(shell.vision_port())
    assert not isinstance(PlainCamera(), NotifyingCamera)
    assert link.idle_wait_s == VisionLink.POLL_WAIT_S
    t0 = time.monotonic()
    link.start()
    link.step(wait_s=link.idle_wait_s)
    assert time.monotonic() - t0 < 60.0
    link.stop()
