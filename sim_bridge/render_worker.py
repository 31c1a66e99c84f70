"""Camera rendering off the physics thread: a spawned process owning the world and renderer.

The simulator sends request tuples ``(request_id, cam_pos_world, R_world_cam, K, width,
height)`` (see :meth:`RenderWorker.submit`) over a pipe and receives
``(request_id, image bytes)``; it never blocks on a render. (moderngl holds the GIL while
drawing, so a thread would stall physics; a process also uses the second core.)
"""

from __future__ import annotations

import multiprocessing as mp
import os
from multiprocessing.connection import Connection

import numpy as np
import psutil

from sim_bridge.render import create_renderer
from sim_bridge.world import World


def _worker(conn: Connection, world_seed: int, backend: str) -> None:
    """Body of the render process: build the world and renderer, report ``("ready",
    backend)``, then answer requests until ``None`` or the pipe closes."""
    renderer = create_renderer(World(world_seed), backend)
    conn.send(("ready", renderer.backend))
    try:
        while True:
            req = conn.recv()
            if req is None:
                break
            rid, c, R, K, w, h = req
            img = renderer.render(np.asarray(c), np.asarray(R), np.asarray(K), w, h)
            conn.send((rid, img.tobytes()))
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        renderer.close()
        conn.close()


class RenderWorker:
    """Handle on one render process. ``submit`` queues a request; ``results`` drains."""

    def __init__(self, world_seed: int, backend: str = "auto", wait_s: float = 0.0) -> None:
        """Start the process; it becomes :attr:`ready` once its world and renderer exist
        (seconds on a loaded machine). ``wait_s`` > 0 blocks up to that long for it."""
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, args=(child, world_seed, backend),
                                 name="swarmsight-render", daemon=True)
        self._proc.start()
        child.close()
        self.backend = "starting"
        self.pending = 0
        self._ready = False
        if wait_s > 0 and not self.wait_ready(wait_s):
            self.close()
            raise RuntimeError("render worker did not start")

    @property
    def ready(self) -> bool:
        """True once the worker has reported its backend and while it lives (non-blocking)."""
        if self._ready and not self._proc.is_alive():
            self._ready = False
            self.backend = "dead"
        try:
            if not self._ready and self._proc.is_alive() and self._conn.poll():
                tag, self.backend = self._conn.recv()
                self._ready = tag == "ready"
        except (EOFError, OSError):
            self._ready = False
        return self._ready

    def wait_ready(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` for :attr:`ready`."""
        if not self._ready and self._conn.poll(timeout_s):
            return self.ready
        return self._ready

    @property
    def alive(self) -> bool:
        """The render process is running."""
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """Process id of the render process."""
        return self._proc.pid

    def submit(self, rid: int, cam_pos: np.ndarray, R: np.ndarray, K: np.ndarray, width: int,
               height: int) -> None:
        """Queue one render: camera position ``cam_pos`` (ENU, m), ``R`` = R_world_cam,
        intrinsics ``K``, image size in pixels; the image comes back from :meth:`results`
        under ``rid``."""
        try:
            self._conn.send((rid, np.asarray(cam_pos).tolist(), np.asarray(R).tolist(),
                             np.asarray(K).tolist(), int(width), int(height)))
            self.pending += 1
        except (OSError, BrokenPipeError):
            self._ready = False

    def results(self) -> list[tuple[int, bytes]]:
        """Rendered ``(rid, row-major uint8 image bytes)`` received so far (non-blocking)."""
        out: list[tuple[int, bytes]] = []
        if not self.ready:
            return out
        try:
            while self.pending and self._conn.poll():
                out.append(self._conn.recv())
                self.pending -= 1
        except (EOFError, OSError):
            self._ready = False  # the worker died; the simulator carries on without frames
            self.pending = 0
        return out

    def fileno(self) -> int:
        """The pipe's file descriptor (so the simulator can ``select`` on the worker)."""
        return self._conn.fileno()

    def cpu_seconds(self) -> float:
        """User + system CPU seconds of the render process so far (0 if it is gone)."""
        try:
            t = psutil.Process(self._proc.pid).cpu_times()
            return float(t.user + t.system)
        except Exception:
            return 0.0

    def close(self) -> None:
        """Ask the process to stop, wait for it (terminate after 5 s), close the pipe."""
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2)
        self._conn.close()


def default_worker_count() -> int:
    """One render process (the physics process is the other core's user)."""
    return 1 if (os.cpu_count() or 1) >= 2 else 0
