"""Low-rate camera snapshots for the run's recording: ``DIR/snapshots/uav<i>/<stamp_us>.jpg``.

A frame sink of the simulator (``SimOptions.frame_sinks``): in every ``period_s`` slot of
the simulated clock (``stamp // period``, the same slots for every camera, so the vehicles'
snapshots of one slot are at most one camera period apart and can be matched against each
other) it JPEG-encodes the first delivered frame of each camera (``quality`` 0-100) and
writes it, named by the capture stamp (integer microseconds of the simulated clock). The recording
(``deploy.recording``) turns them into ``foxglove.CompressedImage`` messages. Agents never
read these files: they get their frames over Zenoh.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from protocol.camera import Frame


class SnapshotSink:
    """Writes one JPEG per camera and ``period_s`` slot of simulated time into ``out_dir``."""

    def __init__(self, out_dir: Path, period_s: float = 2.0, quality: int = 70) -> None:
        self.root = Path(out_dir) / "snapshots"
        self.period_us = int(period_s * 1e6)
        self.quality = int(quality)
        self._last: dict[tuple[int, int], int] = {}
        self.written = 0
        self.failed = 0

    def __call__(self, frame: Frame) -> None:
        key = (frame.vehicle_id, frame.camera_id)
        slot = frame.stamp_us // self.period_us
        if self._last.get(key) == slot:
            return
        self._last[key] = slot
        ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            self.failed += 1
            return
        d = self.root / f"uav{frame.vehicle_id}"
        try:
            d.mkdir(parents=True, exist_ok=True)
            (d / f"{frame.stamp_us}.jpg").write_bytes(buf.tobytes())
            self.written += 1
        except OSError:
            self.failed += 1
