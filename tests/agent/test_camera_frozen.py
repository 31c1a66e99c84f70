"""A frozen camera's repeated frames told from live ones (``agent.camera.FrozenFrameCheck``):
identical pixels while the vehicle's attitude moved on cannot be a live picture."""

from __future__ import annotations

import dataclasses

import numpy as np

from agent.camera import FrozenFrameCheck
from protocol.camera import Frame

K = np.array([[160.0, 0.0, 160.0], [0.0, 160.0, 120.0], [0.0, 0.0, 1.0]])


def _frame(img: np.ndarray, stamp_us: int, yaw: float) -> Frame:
    return Frame(0, 0, stamp_us, img, K, 0.01, -0.02, yaw, 90.0)


def test_repeated_pixels_with_a_moved_attitude_are_frozen() -> None:
    rng = np.random.default_rng(3)
    a = (rng.random((240, 320)) * 255).astype(np.uint8)
    check = FrozenFrameCheck()
    assert not check.frozen(_frame(a, 0, 0.3))  # the first frame has nothing to compare
    assert check.frozen(_frame(a.copy(), 100_000, 0.3 + 0.0035))  # 0.2 deg of IMU noise
    assert check.frozen(_frame(a.copy(), 200_000, 0.3))
    b = a.copy()
    b[10, 10] ^= 1  # one grey level in one pixel: a live sensor
    assert not check.frozen(_frame(b, 300_000, 0.31))
    assert check.frozen_frames == 2


def test_a_still_camera_on_a_still_vehicle_is_not_frozen() -> None:
    # a noise-free synthetic source: the same picture at the same attitude is legitimate
    a = np.full((240, 320), 128, np.uint8)
    check = FrozenFrameCheck()
    f = _frame(a, 0, 0.5)
    assert not check.frozen(f)
    assert not check.frozen(dataclasses.replace(f, stamp_us=100_000))
    # another size, or an empty image, never counts as a repeat
    assert not check.frozen(_frame(np.zeros((120, 160), np.uint8), 200_000, 0.6))
    assert not check.frozen(_frame(np.zeros((0, 0), np.uint8), 300_000, 0.7))
    assert not check.frozen(_frame(np.zeros((0, 0), np.uint8), 400_000, 0.8))
    assert check.frozen_frames == 0
