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


def _thread_cpu_s(stat_text: str) -> float:
    """User + system CPU seconds from one ``/proc/.../stat`` line (fields 14 and 15)."""
    rest = stat_text.rsplit(")", 1)[1].split()  # the name field may hold spaces
    return (int(rest[11]) + int(rest[12])) * _TICK_S


def thread_cpu_groups(named: dict[int, str]) -> dict[str, float]:
    """CPU seconds of the live threads of this process by group: the native thread ids in
    ``named`` go to their given group, Zenoh runtime threads to ``"transport"``, every other
    thread to ``"native_other"``. Threads that ended are not counted."""
    out: dict[str, float] = {}
    root = Path("/proc/self/task")
    try:
        tasks = list(root.iterdir())
    except OSError:
        return out
    for t in tasks:
        try:
            tid = int(t.name)
            comm = (t / "comm").read_text().strip()
            cpu = _thread_cpu_s((t / "stat").read_text())
        except (OSError, ValueError, IndexError):
            continue
        if tid in named:
            group = named[tid]
        elif comm.startswith(ZENOH_THREAD_PREFIXES):
            group = "transport"
        else:
            group = "native_other"
        out[group] = out.get(group, 0.0) + cpu
    return out
