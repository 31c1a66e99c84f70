"""The vision engine in a process of its own, one per agent.

:class:`ProcessVision` is the agent-side handle: it starts the worker (multiprocessing,
``spawn`` context: the agent holds a Zenoh session, and a forked child of such a process
hangs), hands it one job at a time over a pipe (``agent.vision_engine.FrameJob`` /
``NeighbourJob``) and takes back results, the engine's stats changes and its CPU seconds per
stage. One job in flight at most: the latest-value slots of the pump
(``agent.vision_link.VisionLink``) hold what waits, so nothing buffers without bound. The
worker never opens a Zenoh session or any socket: the agent keeps all networking.

Failure handling: a worker that died (any signal, any exit) or that sits on one job for
more than ``job_timeout_s`` is reported by :meth:`ProcessVision.poll` as ``died``; the pump
then calls :meth:`ProcessVision.restart` (the numba kernels load from their on-disk cache,
so a restart costs the interpreter start and the warm-up). The worker ends by itself when
the agent's end of the pipe closes (the agent was killed).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

from agent.vision_jobs import (
    EngineConfig,
    FixResult,
    FrameJob,
    FrameResult,
    NeighbourJob,
    StageCpu,
    VisionStats,
)

#: thread pools of the numeric libraries: one thread each inside the worker (on two shared
#: cores a pool's spinning threads cost more CPU than they save)
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


@dataclass
class WorkerReport:
    """What one :meth:`ProcessVision.poll` brought back: finished jobs' results, whether
    the worker became ready (its warm-up seconds) or died, and error texts of jobs that
    raised (the worker goes on)."""

    results: list[FrameResult | FixResult] = field(default_factory=list)
    ready_s: float | None = None
    died: str | None = None
    errors: list[str] = field(default_factory=list)


def _worker_main(conn: Connection, cfg: EngineConfig) -> None:
    """The worker process: warm up, then serve jobs until "stop" or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the agent stops us (Ctrl-C reaches both)
    # OpenCV and the compiled kernels load here, in the worker, never in the agent
    from agent.vision_engine import start_engine  # noqa: PLC0415

    stats, cpu = VisionStats(), StageCpu()
    engine, ready_s = start_engine(cfg, stats, cpu)
    base = stats.snapshot()
    conn.send(("ready", ready_s))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return  # the agent is gone
        if msg[0] == "stop":
            return
        try:
            job = msg[1]
            res: FrameResult | FixResult = (engine.own_frame(job) if isinstance(job, FrameJob)
                                            else engine.neighbour_frame(job))
            snap = stats.snapshot()
            reply: tuple = ("done", res, VisionStats.delta(snap, base), cpu.snapshot(),
                            time.process_time())
            base = snap
        except Exception as exc:  # a bad job must not end the worker; the agent logs it
            reply = ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}",
                     cpu.snapshot(), time.process_time())
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


class ProcessVision:
    """Agent-side handle of the vision worker process (module docstring).

    ``stats`` receives the worker's counter changes; ``cpu`` its CPU seconds per stage
    (summed over worker restarts) plus ``vision_other`` (the rest of the worker's process
    CPU time: IPC, warm-up, library threads).
    """

    def __init__(self, cfg: EngineConfig, stats: VisionStats, cpu: StageCpu,
                 job_timeout_s: float = 60.0) -> None:
        self.cfg = cfg
        self.stats = stats
        self.cpu = cpu
        # generous: a job may compile a kernel the warm-up did not touch (seconds with a
        # warm cache, minutes on a fresh install under load) and a restart recompiles from
        # scratch; meanwhile the agent holds on its own no-estimate failsafe
        self.job_timeout_s = float(job_timeout_s)
        self.restarts = 0
        self._ctx = mp.get_context("spawn")
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        self._ready = False
        self._job_since: float | None = None
        self._cpu_seen: dict[str, float] = {}  # this worker's stage totals so far
        self._proc_seen = 0.0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start a worker (returns at once; :meth:`poll` reports when it is ready)."""
        for k, v in SINGLE_THREAD_ENV.items():
            os.environ.setdefault(k, v)  # inherited by the spawned interpreter
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child, self.cfg),
                                 name=f"vision{self.cfg.vehicle_id}", daemon=True)
        proc.start()
        child.close()
        self._proc, self._conn = proc, parent
        self._ready = False
        self._job_since = None
        self._cpu_seen, self._proc_seen = {}, 0.0

    def restart(self) -> None:
        """End the current worker (if any is left) and start a new one."""
        self._end(kill=True)
        self.restarts += 1
        self.start()

    def stop(self, timeout_s: float = 3.0) -> None:
        """Ask the worker to end; kill it if it does not within ``timeout_s``."""
        if self._conn is not None:
            with contextlib.suppress(OSError, ValueError):
                self._conn.send(("stop",))
        proc = self._proc
        if proc is not None:
            proc.join(timeout_s)
        self._end(kill=True)

    def _end(self, kill: bool) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self._ready = False
        self._job_since = None
        if proc is not None:
            if kill and proc.is_alive():
                proc.kill()
            proc.join(3.0)
            with contextlib.suppress(ValueError):
                proc.close()
        if conn is not None:
            conn.close()

    # ---------------------------------------------------------------- state
    @property
    def pid(self) -> int | None:
        """The worker's process id (None when there is none)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def ready(self) -> bool:
        """The worker is warmed up and alive."""
        return self._ready

    @property
    def idle(self) -> bool:
        """Ready and no job in flight."""
        return self._ready and self._job_since is None

    # ---------------------------------------------------------------- jobs
    def submit(self, job: FrameJob | NeighbourJob) -> None:
        """Hand the worker a job; it must be :attr:`idle`."""
        if not self.idle or self._conn is None:
            raise RuntimeError("vision worker is not idle")
        try:
            self._conn.send(("job", job))
        except (BrokenPipeError, OSError):
            return  # the worker died: the next poll reports it
        self._job_since = time.monotonic()

    def _take_cpu(self, stage_s: dict[str, float], proc_s: float) -> None:
        """Fold the worker's cumulative stage CPU (``stage_s``) and process CPU (``proc_s``)
        into ``cpu`` as increments; what no stage holds goes to ``vision_other``."""
        d_stages = 0.0
        for k, v in stage_s.items():
            d = v - self._cpu_seen.get(k, 0.0)
            if d > 0:
                self.cpu.add(k, d)
                d_stages += d
        self._cpu_seen = dict(stage_s)
        d_other = (proc_s - self._proc_seen) - d_stages
        self._proc_seen = proc_s
        if d_other > 0:
            self.cpu.add("vision_other", d_other)

    def poll(self, timeout_s: float) -> WorkerReport:
        """Wait up to ``timeout_s`` for the worker; return what it sent (module docstring)."""
        rep = WorkerReport()
        conn, proc = self._conn, self._proc
        if conn is None or proc is None:
            rep.died = "not running"
            return rep
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            left = deadline - time.monotonic()
            try:
                has = conn.poll(max(0.0, left))
                msg = conn.recv() if has else None
            except (EOFError, OSError):
                rep.died = f"worker ended (exit code {proc.exitcode})"
                return rep
            if msg is None:
                break
            if msg[0] == "ready":
                self._ready = True
                rep.ready_s = float(msg[1])
            elif msg[0] == "done":
                self._job_since = None
                rep.results.append(msg[1])
                self.stats.merge(msg[2])
                self._take_cpu(msg[3], msg[4])
            elif msg[0] == "error":
                self._job_since = None
                rep.errors.append(str(msg[1]))
                self._take_cpu(msg[2], msg[3])
            if not conn.poll(0):
                break
            deadline = time.monotonic()
        if not proc.is_alive():
            rep.died = f"worker ended (exit code {proc.exitcode})"
        elif self._job_since is not None and \
                time.monotonic() - self._job_since > self.job_timeout_s:
            rep.died = f"worker stuck on one job for more than {self.job_timeout_s:.0f} s"
        return rep
