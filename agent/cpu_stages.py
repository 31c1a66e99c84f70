"""CPU seconds of this process's threads, grouped: the part of the per-stage CPU table that
no ``time.thread_time`` bracket can see (native library threads).

Linux only (``/proc/self/task``); elsewhere the groups come back empty. Resolution: the
kernel's clock tick (10 ms).
"""

from __future__ import annotations

import os
from pathlib import Path

#: thread names of the Zenoh runtime (tokio workers: receive, transmit, network, accept,
#: application callbacks)
ZENOH_THREAD_PREFIXES = ("rx-", "tx-", "net-", "acc-", "app-")
_TICK_S = 1.0 / (os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)


#: thread name by (tid, start time in ticks): a name is read once per thread, not per call
_COMM: dict[tuple[int, int], str] = {}


def thread_cpu_groups(named: dict[int, str]) -> dict[str, float]:
    """CPU seconds of the live threads of this process by group: the native thread ids in
    ``named`` go to their given group, Zenoh runtime threads to ``"transport"``, every other
    thread to ``"native_other"``. Threads that ended are not counted. One ``stat`` read per
    thread (names are cached by thread id and start time)."""
    out: dict[str, float] = {}
    root = Path("/proc/self/task")
    try:
        tasks = os.listdir(root)
    except OSError:
        return out
    live: set[tuple[int, int]] = set()
    for name in tasks:
        try:
            tid = int(name)
            fd = os.open(f"/proc/self/task/{name}/stat", os.O_RDONLY)
            try:
                stat = os.read(fd, 1024)
            finally:
                os.close(fd)
            rest = stat.rsplit(b")", 1)[1].split()
            cpu = (int(rest[11]) + int(rest[12])) * _TICK_S
            key = (tid, int(rest[19]))
            comm = _COMM.get(key)
            if comm is None:
                comm = _COMM[key] = (root / name / "comm").read_text().strip()
        except (OSError, ValueError, IndexError):
            continue
        live.add(key)
        if tid in named:
            group = named[tid]
        elif comm.startswith(ZENOH_THREAD_PREFIXES):
            group = "transport"
        else:
            group = "native_other"
        out[group] = out.get(group, 0.0) + cpu
    for key in [k for k in _COMM if k not in live]:
        del _COMM[key]
    return out
