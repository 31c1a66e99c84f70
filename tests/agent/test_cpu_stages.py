"""Thread CPU groups of the agent process (Linux /proc): named threads, Zenoh's runtime
threads, the rest."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from agent.cpu_stages import thread_cpu_groups


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc (Linux)")
def test_a_busy_named_thread_is_counted_in_its_group() -> None:
    tid: list[int] = []
    done = threading.Event()
    spins = [0]

    def busy() -> None:
        tid.append(threading.get_native_id())
        t0 = time.thread_time()
        while time.thread_time() - t0 < 0.3:  # 0.3 s of CPU (not wall) time
            spins[0] += 1
        done.wait()

    th = threading.Thread(target=busy)
    th.start()
    while not tid:
        time.sleep(0.01)
    while not _spent(tid[0]):  # the kernel's 10 ms ticks catch up with the spinning
        time.sleep(0.02)
    groups = thread_cpu_groups({tid[0]: "worker"})
    done.set()
    th.join()
    assert groups["worker"] >= 0.2
    assert "native_other" in groups  # this (main) thread


def _spent(tid: int) -> bool:
    return thread_cpu_groups({tid: "w"}).get("w", 0.0) >= 0.25
